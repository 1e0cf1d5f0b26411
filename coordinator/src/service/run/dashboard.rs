//! What the operator's page shows of a run, as one snapshot: the page draws it, and scripts read
//! it as JSON (`GET /api/status`). Taken under the run's lock, so its numbers agree with each
//! other and with the Status RPC at that moment.

use super::super::roster::{Throughput, WorkerRow};
use super::super::search::Search;
use super::{Counters, Run};
use serde::Serialize;
use std::collections::HashMap;
use std::time::UNIX_EPOCH;

#[derive(Clone, Debug, Serialize)]
pub struct Dashboard {
    /// "evolution" or "batch" (a benchmark spread over the workers).
    pub kind: &'static str,
    pub run: RunInfo,
    /// Whether larger fitness is better (the driving objectives) or smaller (textbook ones).
    pub maximize: bool,
    /// Best, mean and median fitness per completed generation (null where not known: the
    /// generations before a resume without a history file). A long run's is thinned to at most
    /// [`HISTORY_POINTS`] generations, evenly spaced, the last one always kept.
    pub history: Vec<HistoryPoint>,
    pub workers: Vec<WorkerRow>,
    pub throughput: Throughput,
    pub counters: Counters,
    /// The last checkpoint written by this process.
    pub checkpoint: Option<CheckpointInfo>,
    pub batch: Option<BatchProgress>,
}

#[derive(Clone, Debug, Serialize)]
pub struct RunInfo {
    pub run_id: String,
    pub objective: String,
    pub dimension: usize,
    pub population: usize,
    pub generation: u64,
    pub max_generations: Option<u64>,
    /// Candidates evaluated (a batch: tasks done).
    pub evaluations: u64,
    pub max_evaluations: Option<u64>,
    pub elapsed_seconds: f64,
    /// At this process's rate so far, until the generation or evaluation budget is spent.
    pub eta_seconds: Option<f64>,
    pub sigma: Option<f64>,
    pub best_fitness: Option<f64>,
    pub best_ever_fitness: Option<f64>,
    pub workers_connected: usize,
    pub tasks_in_flight: usize,
    pub finished: bool,
    /// The stopping rule that fired (or why the run stopped), once it has.
    pub termination: Option<String>,
    pub restarts: u32,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct HistoryPoint {
    pub generation: u64,
    pub best: Option<f64>,
    pub mean: Option<f64>,
    pub median: Option<f64>,
}

#[derive(Clone, Debug, Serialize)]
pub struct CheckpointInfo {
    pub path: String,
    pub generation: u64,
    /// Seconds since the Unix epoch.
    pub written_at: f64,
    pub bytes: u64,
}

/// A batch's episodes, all and per label (a benchmark's task and condition), in task order.
#[derive(Clone, Debug, Serialize)]
pub struct BatchProgress {
    pub episodes_done: usize,
    pub episodes: usize,
    pub groups: Vec<BatchGroup>,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct BatchGroup {
    pub label: String,
    pub episodes_done: usize,
    pub episodes: usize,
    /// Episodes that reported a `success` metric of 1, and of those that reported one.
    pub successes: usize,
    pub with_success: usize,
}

/// The most generations the page's JSON carries: it is fetched every two seconds, and a chart
/// 900 pixels wide shows no more.
pub const HISTORY_POINTS: usize = 2000;

/// Every `stride`-th point of `points` and the last, with the stride that keeps them within
/// `max`.
fn thinned<T: Clone>(points: &[T], max: usize) -> Vec<T> {
    if points.len() <= max {
        return points.to_vec();
    }
    let stride = points.len().div_ceil(max.max(2) - 1).max(1);
    let mut out: Vec<T> = points.iter().step_by(stride).cloned().collect();
    if !(points.len() - 1).is_multiple_of(stride) {
        out.extend(points.last().cloned());
    }
    out
}

fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

impl Run {
    /// The page's snapshot of the run now.
    pub fn dashboard(&self) -> Dashboard {
        let status = self.status();
        let stop = self.run_config().map(|c| &c.cma.stop);
        let max_generations = stop.and_then(|s| s.max_generations);
        let max_evaluations = stop.and_then(|s| s.max_evaluations);
        let elapsed = self.started.elapsed().as_secs_f64();
        let run = RunInfo {
            run_id: status.run_id,
            objective: status.objective,
            dimension: self.search.dimension(),
            population: self.search.population(),
            generation: status.generation,
            max_generations,
            evaluations: status.evaluations,
            max_evaluations,
            elapsed_seconds: elapsed,
            eta_seconds: self.eta(
                elapsed,
                status.evaluations,
                max_generations,
                max_evaluations,
            ),
            sigma: finite(status.sigma),
            best_fitness: finite(status.best_fitness),
            best_ever_fitness: finite(status.best_ever_fitness),
            workers_connected: status.workers_connected as usize,
            tasks_in_flight: status.tasks_in_flight as usize,
            finished: status.finished,
            termination: self.finished.as_ref().map(|t| t.to_string()),
            restarts: status.restarts,
        };
        let history = thinned(&self.curve, HISTORY_POINTS)
            .iter()
            .map(|p| HistoryPoint {
                generation: p.generation,
                best: finite(p.best),
                mean: finite(p.mean),
                median: finite(p.median),
            })
            .collect();
        // A worker id may have more than one stream open (a reconnect before the old one closed).
        let mut in_flight: HashMap<&str, usize> = HashMap::new();
        for slot in self.workers.values() {
            *in_flight.entry(slot.id.as_str()).or_default() += slot.outstanding.len();
        }
        let workers = self.roster.rows(
            |id| in_flight.get(id).copied().unwrap_or(0),
            |id| {
                self.dropped.get(id).cloned().or_else(|| {
                    self.failures
                        .iter()
                        .rev()
                        .find(|(f, _)| f == id)
                        .map(|(_, why)| format!("stopped on its own error: {why}"))
                })
            },
        );
        let checkpoint = self
            .writer
            .as_ref()
            .and_then(|w| w.last_written())
            .map(|w| CheckpointInfo {
                path: w.path.display().to_string(),
                generation: w.generation,
                written_at: w
                    .at
                    .duration_since(UNIX_EPOCH)
                    .map_or(0.0, |d| d.as_secs_f64()),
                bytes: w.bytes,
            });
        Dashboard {
            kind: match self.search {
                Search::Evolve { .. } => "evolution",
                Search::Batch { .. } => "batch",
            },
            run,
            maximize: self.search.maximize(),
            history,
            workers,
            throughput: self.roster.throughput(),
            counters: self.counters.clone(),
            checkpoint,
            batch: self.batch_progress(),
        }
    }

    /// Seconds left at the evaluation rate of this process so far (None without a budget, or
    /// before the first result). `evaluations` counts a batch's tasks done so far.
    fn eta(
        &self,
        elapsed: f64,
        evaluations: u64,
        max_generations: Option<u64>,
        max_evaluations: Option<u64>,
    ) -> Option<f64> {
        if self.finished.is_some() {
            return Some(0.0);
        }
        let done = evaluations.saturating_sub(self.evaluations_at_start);
        let rate = done as f64 / elapsed;
        if done == 0 || !rate.is_finite() {
            return None;
        }
        let left = match &self.search {
            Search::Batch { config, .. } => Some(config.tasks.len() as u64),
            Search::Evolve { .. } => {
                let by_generations = max_generations.map(|g| g * self.search.population() as u64);
                by_generations.into_iter().chain(max_evaluations).min()
            }
        }?
        .saturating_sub(evaluations);
        Some(left as f64 / rate)
    }

    fn batch_progress(&self) -> Option<BatchProgress> {
        let Search::Batch { config, results } = &self.search else {
            return None;
        };
        let mut groups: Vec<BatchGroup> = Vec::new();
        for (i, task) in config.tasks.iter().enumerate() {
            let episodes = match (results, &self.generation) {
                (Some(all), _) => all.get(i).map(Vec::as_slice),
                (None, Some(g)) => g.results[i].as_ref().map(|r| r.episodes.as_slice()),
                (None, None) => None,
            };
            let at = match groups.iter().position(|g| g.label == task.label) {
                Some(at) => at,
                None => {
                    groups.push(BatchGroup {
                        label: task.label.clone(),
                        episodes_done: 0,
                        episodes: 0,
                        successes: 0,
                        with_success: 0,
                    });
                    groups.len() - 1
                }
            };
            let group = &mut groups[at];
            group.episodes += task.episode_seeds.len();
            for e in episodes.unwrap_or_default() {
                group.episodes_done += 1;
                if let Some(s) = e.metrics.get("success") {
                    group.with_success += 1;
                    group.successes += (*s == 1.0) as usize;
                }
            }
        }
        Some(BatchProgress {
            episodes_done: groups.iter().map(|g| g.episodes_done).sum(),
            episodes: groups.iter().map(|g| g.episodes).sum(),
            groups,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::thinned;

    #[test]
    fn a_long_history_is_thinned_evenly_and_keeps_its_last_generation() {
        let short: Vec<u32> = (1..=10).collect();
        assert_eq!(thinned(&short, 2000), short);
        assert!(thinned::<u32>(&[], 2000).is_empty());
        for n in [2000, 2001, 4000, 9999, 300_000] {
            let all: Vec<u32> = (1..=n).collect();
            let t = thinned(&all, 2000);
            assert!(t.len() <= 2000, "{n}: {}", t.len());
            assert!(t.len() >= 1000, "{n}: {}", t.len());
            assert_eq!((t[0], *t.last().unwrap()), (1, n));
            let gaps: Vec<u32> = t.windows(2).map(|w| w[1] - w[0]).collect();
            assert!(
                gaps[..gaps.len() - 1].iter().all(|g| *g == gaps[0]),
                "{n}: even"
            );
        }
    }
}
