//! Who has worked on the run, for the operator's page: one record per worker id, kept after the
//! worker leaves (a reconnecting worker finds its own row), and the throughput of the last
//! minutes. The run calls it at each join, leave, answer and missed lease; it decides nothing.

use serde::Serialize;
use std::collections::{BTreeMap, VecDeque};
use std::time::{Duration, Instant};

/// How far back the throughput looks.
pub const WINDOW: Duration = Duration::from_secs(300);
/// The width of one bar of the throughput series.
pub const BUCKET: Duration = Duration::from_secs(10);

/// One worker id's record.
#[derive(Clone, Debug, Default)]
struct Record {
    address: Option<String>,
    /// Streams open under this id (a worker may reconnect before its old stream is noticed
    /// closed).
    streams: u32,
    tasks_done: u64,
    duplicates: u64,
    rejected: u64,
    last_rejection: Option<String>,
    leases_expired: u64,
    env_steps: u64,
    last_seen: Option<Instant>,
}

/// A worker as the page shows it.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct WorkerRow {
    pub id: String,
    /// The peer address of its last stream, as the coordinator saw it.
    pub address: Option<String>,
    pub connected: bool,
    /// Results accepted.
    pub tasks_done: u64,
    /// Results dropped as duplicates (a tail copy another worker finished first).
    pub duplicates: u64,
    pub in_flight: usize,
    pub rejected: u64,
    pub last_rejection: Option<String>,
    pub leases_expired: u64,
    pub env_steps: u64,
    /// Seconds since it last joined, answered or left.
    pub last_seen_seconds: Option<f64>,
    /// Why it was dropped for the run, or why it stopped on its own error.
    pub removed: Option<String>,
}

/// Tasks and environment steps per second, over the window and per bucket.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Throughput {
    pub window_seconds: f64,
    pub tasks_per_second: f64,
    pub env_steps_per_second: f64,
    pub bucket_seconds: f64,
    /// Oldest first; the last bucket is the one now filling.
    pub series: Vec<Rate>,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Rate {
    /// The bucket's start, in seconds before now (negative).
    pub seconds: f64,
    pub tasks_per_second: f64,
    pub env_steps_per_second: f64,
}

#[derive(Debug)]
pub struct Roster {
    records: BTreeMap<String, Record>,
    /// Answered tasks: when, and the environment steps their episodes took.
    answered: VecDeque<(Instant, u64)>,
    started: Instant,
}

impl Default for Roster {
    fn default() -> Self {
        Roster {
            records: BTreeMap::new(),
            answered: VecDeque::new(),
            started: Instant::now(),
        }
    }
}

impl Roster {
    fn record(&mut self, id: &str) -> &mut Record {
        let r = self.records.entry(id.to_string()).or_default();
        r.last_seen = Some(Instant::now());
        r
    }

    pub fn joined(&mut self, id: &str) {
        self.record(id).streams += 1;
    }

    /// Where the worker's newest stream comes from.
    pub fn address(&mut self, id: &str, address: String) {
        self.record(id).address = Some(address);
    }

    pub fn left(&mut self, id: &str) {
        let r = self.record(id);
        r.streams = r.streams.saturating_sub(1);
    }

    /// An answer that was accepted (`duplicate` false) or dropped as a duplicate: work done
    /// either way, so it counts in the throughput.
    pub fn answered(&mut self, id: &str, env_steps: u64, duplicate: bool) {
        let r = self.record(id);
        match duplicate {
            true => r.duplicates += 1,
            false => r.tasks_done += 1,
        }
        r.env_steps += env_steps;
        let now = Instant::now();
        self.answered.push_back((now, env_steps));
        while self
            .answered
            .front()
            .is_some_and(|(t, _)| now.duration_since(*t) > WINDOW)
        {
            self.answered.pop_front();
        }
    }

    pub fn rejected(&mut self, id: &str, reason: &str) {
        let r = self.record(id);
        r.rejected += 1;
        r.last_rejection = Some(reason.chars().take(300).collect());
    }

    /// A lease of this worker's expired (not a sign of life: last seen is left as it was).
    pub fn lease_expired(&mut self, id: &str) {
        self.records
            .entry(id.to_string())
            .or_default()
            .leases_expired += 1;
    }

    /// Every worker id seen, in id order. `in_flight` and `removed` come from the run.
    pub fn rows(
        &self,
        in_flight: impl Fn(&str) -> usize,
        removed: impl Fn(&str) -> Option<String>,
    ) -> Vec<WorkerRow> {
        let now = Instant::now();
        self.records
            .iter()
            .map(|(id, r)| WorkerRow {
                id: id.clone(),
                address: r.address.clone(),
                connected: r.streams > 0,
                tasks_done: r.tasks_done,
                duplicates: r.duplicates,
                in_flight: in_flight(id),
                rejected: r.rejected,
                last_rejection: r.last_rejection.clone(),
                leases_expired: r.leases_expired,
                env_steps: r.env_steps,
                last_seen_seconds: r.last_seen.map(|t| now.duration_since(t).as_secs_f64()),
                removed: removed(id),
            })
            .collect()
    }

    /// The rates over the window (or since the start, when that is shorter), and per bucket.
    pub fn throughput(&self) -> Throughput {
        let now = Instant::now();
        let span = now.duration_since(self.started).min(WINDOW).as_secs_f64();
        let buckets = (WINDOW.as_secs() / BUCKET.as_secs()) as usize;
        let mut counts = vec![(0u64, 0u64); buckets];
        for (t, e) in &self.answered {
            let back = (now.duration_since(*t).as_secs_f64() / BUCKET.as_secs_f64()) as usize;
            if back < buckets {
                let b = &mut counts[buckets - 1 - back];
                b.0 += 1;
                b.1 += e;
            }
        }
        // The buckets span the window.
        let (tasks, steps) = counts
            .iter()
            .fold((0u64, 0u64), |(n, s), (bn, bs)| (n + bn, s + bs));
        let per_second = |v: u64| if span > 0.0 { v as f64 / span } else { 0.0 };
        let width = BUCKET.as_secs_f64();
        // Buckets from before the start would read as idle time; they are left out.
        let since_start = now.duration_since(self.started).as_secs_f64();
        let series = counts
            .iter()
            .enumerate()
            .map(|(i, &(n, s))| (-((buckets - i) as f64) * width, n, s))
            .filter(|(start, _, _)| -start < since_start + width)
            .map(|(seconds, n, s)| {
                // The oldest bucket may reach back before the start: the rate is over the part
                // after it.
                let span = (since_start + seconds + width).clamp(1e-9, width);
                Rate {
                    seconds,
                    tasks_per_second: n as f64 / span,
                    env_steps_per_second: s as f64 / span,
                }
            })
            .collect();
        Throughput {
            window_seconds: span,
            tasks_per_second: per_second(tasks),
            env_steps_per_second: per_second(steps),
            bucket_seconds: width,
            series,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_worker_keeps_its_row_across_streams_and_after_it_leaves() {
        let mut r = Roster::default();
        r.joined("a");
        r.address("a", "127.0.0.1:5000".into());
        r.answered("a", 100, false);
        r.rejected("a", "episode 0 return is not finite (NaN)");
        r.lease_expired("a");
        r.joined("a");
        r.address("a", "127.0.0.1:5001".into());
        r.left("a");
        r.joined("b");
        r.answered("b", 40, true);
        let rows = r.rows(|id| (id == "b") as usize, |_| None);
        assert_eq!(rows.len(), 2);
        let a = &rows[0];
        assert_eq!(a.id, "a");
        assert!(a.connected, "one of its two streams is still open");
        assert_eq!(a.address.as_deref(), Some("127.0.0.1:5001"));
        assert_eq!((a.tasks_done, a.rejected, a.leases_expired), (1, 1, 1));
        assert!(a.last_rejection.as_deref().unwrap().contains("not finite"));
        assert_eq!((rows[1].duplicates, rows[1].in_flight), (1, 1));
        r.left("a");
        r.left("a");
        assert!(!r.rows(|_| 0, |_| None)[0].connected);
        let t = r.throughput();
        assert!(t.tasks_per_second > 0.0);
        // One bucket, younger than its width: its rate is over the time since the start.
        let last = t.series.last().unwrap();
        assert_eq!(t.series.len(), 1);
        assert!(last.env_steps_per_second > 140.0 / 10.0, "{last:?}");
    }
}
