//! One generation's bookkeeping: its candidates, their episode seeds, the leases handed to
//! workers and the results that came back. Results are stored by candidate index, so the order in
//! which they arrive never matters.

use proto::EpisodeStats;
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::{Duration, Instant};

/// A task counts as a straggler, worth a second copy on an idle worker, once it has run this
/// many times longer than the generation's median result so far.
pub const STRAGGLER_FACTOR: u32 = 2;

/// Identifies one connected worker stream (a reconnecting worker gets a new key).
pub type WorkerKey = u64;

/// A candidate whose results this many different workers had rejected cannot be evaluated:
/// the run ends with an error that names it and their reasons. (One hostile worker cannot
/// end a run so, and an honest cluster does not retry a broken candidate forever.)
pub const UNEVALUABLE_AFTER: usize = 3;

/// A result of candidate `candidate` from `worker_id` that was rejected, and why.
#[derive(Clone, Debug)]
pub struct Refusal {
    pub worker: WorkerKey,
    pub worker_id: String,
    pub reason: String,
}

/// A task handed to a worker, valid until `deadline`.
#[derive(Clone, Debug)]
pub struct Lease {
    pub task_id: u64,
    pub worker: WorkerKey,
    pub issued: Instant,
    pub deadline: Instant,
}

/// The accepted result of one candidate.
#[derive(Clone, Debug)]
pub struct CandidateResult {
    pub fitness: f64,
    pub episodes: Vec<EpisodeStats>,
}

impl CandidateResult {
    /// The same numbers to the bit (rollouts are deterministic on one CPU type).
    pub fn same(&self, other: &CandidateResult) -> bool {
        self.fitness.to_bits() == other.fitness.to_bits()
            && self.episodes.len() == other.episodes.len()
            && self
                .episodes
                .iter()
                .zip(&other.episodes)
                .all(|(a, b)| same_episode(a, b))
    }
}

fn same_episode(a: &EpisodeStats, b: &EpisodeStats) -> bool {
    let metrics = |e: &EpisodeStats| {
        let mut m: Vec<(String, u64)> = e
            .metrics
            .iter()
            .map(|(k, v)| (k.clone(), v.to_bits()))
            .collect();
        m.sort();
        m
    };
    a.seed == b.seed
        && a.episode_return.to_bits() == b.episode_return.to_bits()
        && a.steps == b.steps
        && a.detail == b.detail
        && metrics(a) == metrics(b)
}

/// A valid result of a candidate, and the worker it came from.
#[derive(Clone, Debug)]
pub struct Opinion {
    pub worker: WorkerKey,
    pub worker_id: String,
    pub result: CandidateResult,
}

/// What the opinions of a candidate under verification settle.
#[derive(Debug, PartialEq)]
pub enum Verdict {
    /// Another worker's result is needed.
    Wait,
    /// Two agree: opinion `winner` stands, and the workers of `liars` gave other numbers.
    Settled { winner: usize, liars: Vec<usize> },
    /// Three or more workers, no two agreeing.
    Split,
}

/// Two identical results settle a candidate; the others are wrong.
pub fn verdict(opinions: &[Opinion]) -> Verdict {
    for i in 0..opinions.len() {
        for j in i + 1..opinions.len() {
            if opinions[i].result.same(&opinions[j].result) {
                let liars = (0..opinions.len())
                    .filter(|&k| !opinions[k].result.same(&opinions[i].result))
                    .collect();
                return Verdict::Settled { winner: i, liars };
            }
        }
    }
    if opinions.len() >= 3 {
        Verdict::Split
    } else {
        Verdict::Wait
    }
}

pub struct Generation {
    pub index: u64,
    pub candidates: Vec<Vec<f64>>,
    /// Each candidate's episode seeds: in an evolution the same for all (common random
    /// numbers); in a batch each task names its own episodes.
    pub seeds: Vec<Vec<u64>>,
    pub results: Vec<Option<CandidateResult>>,
    /// Active leases per candidate (more than one while its tail is duplicated).
    pub leases: Vec<Vec<Lease>>,
    /// Times each candidate has been issued (more than once: re-issued).
    pub issued: Vec<u32>,
    pub remaining: usize,
    pub started: Instant,
    /// How long each accepted result took, from issue to acceptance.
    pub durations: Vec<Duration>,
    /// Candidates the lease timer already woke idle workers for (once each).
    pub nudged: Vec<bool>,
    /// Rejected results per candidate: a candidate never goes back to a worker that failed it.
    pub refused: Vec<Vec<Refusal>>,
    /// Candidates already logged as refused by every connected worker (once each).
    pub stranded: Vec<bool>,
    /// Valid results per candidate, by worker. A candidate under verification is settled (its
    /// `results` entry set) only once two of them agree.
    pub opinions: Vec<Vec<Opinion>>,
    /// Candidates whose result a second worker must confirm.
    pub verify: Vec<bool>,
}

/// Whether verification with `seed` samples candidate `candidate` of generation `generation`:
/// a keyed hash below `fraction`. Workers cannot tell which tasks will be checked without the
/// seed, which stays with the coordinator.
pub fn sampled(seed: u64, generation: u64, candidate: usize, fraction: f64) -> bool {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7665_7269_6679);
    rng.set_stream(generation);
    rng.set_word_pos(2 * candidate as u128);
    let u = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
    u < fraction
}

/// The k episode seeds every candidate of generation `generation` shares (common random
/// numbers): drawn from the run's `episode_seed`, on a ChaCha stream per generation.
pub fn episode_seeds(episode_seed: u64, generation: u64, k: usize) -> Vec<u64> {
    let mut rng = ChaCha8Rng::seed_from_u64(episode_seed);
    rng.set_stream(generation);
    (0..k).map(|_| rng.next_u64()).collect()
}

impl Generation {
    pub fn new(index: u64, candidates: Vec<Vec<f64>>, seeds: Vec<Vec<u64>>) -> Generation {
        let lambda = candidates.len();
        assert_eq!(
            seeds.len(),
            lambda,
            "one list of episode seeds per candidate"
        );
        Generation {
            index,
            candidates,
            seeds,
            results: vec![None; lambda],
            leases: vec![Vec::new(); lambda],
            issued: vec![0; lambda],
            remaining: lambda,
            started: Instant::now(),
            durations: Vec::new(),
            nudged: vec![false; lambda],
            refused: vec![Vec::new(); lambda],
            stranded: vec![false; lambda],
            opinions: vec![Vec::new(); lambda],
            verify: vec![false; lambda],
        }
    }

    /// The next candidate to give `worker`: the first one nobody holds; failing that (the
    /// generation's tail), a straggler held by fewest other workers, up to `max_copies`
    /// leases, so a slow worker cannot stall the generation (the first result wins). Tasks
    /// that are merely still running are not copied: a copy would keep its worker busy into
    /// the next generation for nothing.
    pub fn pick(&self, worker: WorkerKey, max_copies: usize, now: Instant) -> Option<usize> {
        // Never back to a worker that failed it, nor, for a second opinion, to the one whose
        // result is to be confirmed.
        let open = |i: &usize| {
            self.results[*i].is_none()
                && self.refused[*i].iter().all(|r| r.worker != worker)
                && self.opinions[*i].iter().all(|o| o.worker != worker)
        };
        if let Some(i) = (0..self.candidates.len()).find(|i| open(i) && self.leases[*i].is_empty())
        {
            return Some(i);
        }
        (0..self.candidates.len())
            .filter(|i| {
                open(i)
                    && self.leases[*i].len() < max_copies
                    && self.leases[*i].iter().all(|l| l.worker != worker)
                    && self.straggler_from(*i).is_some_and(|t| t <= now)
            })
            .min_by_key(|i| self.leases[*i].len())
    }

    /// When candidate `i`'s newest lease becomes a straggler: STRAGGLER_FACTOR times the median
    /// of this generation's results after it was issued (unknown before any result is in).
    pub fn straggler_from(&self, i: usize) -> Option<Instant> {
        let newest = self.leases[i].iter().map(|l| l.issued).max()?;
        let mut d = self.durations.clone();
        d.sort();
        let median = *d.get(d.len() / 2)?;
        Some(newest + median * STRAGGLER_FACTOR)
    }

    /// The next moment an open candidate that can take another copy becomes a straggler, for
    /// the lease timer to wake idle workers once.
    pub fn next_straggler(&self, max_copies: usize) -> Option<(usize, Instant)> {
        (0..self.candidates.len())
            .filter(|&i| {
                self.results[i].is_none()
                    && !self.nudged[i]
                    && !self.leases[i].is_empty()
                    && self.leases[i].len() < max_copies
            })
            .filter_map(|i| Some((i, self.straggler_from(i)?)))
            .min_by_key(|&(_, t)| t)
    }

    /// Drops leases past their deadline; returns the worker of each.
    pub fn expire(&mut self, now: Instant) -> Vec<WorkerKey> {
        let mut expired = Vec::new();
        for leases in &mut self.leases {
            expired.extend(
                leases
                    .iter()
                    .filter(|l| l.deadline <= now)
                    .map(|l| l.worker),
            );
            leases.retain(|l| l.deadline > now);
        }
        expired
    }

    /// The different workers (by id) that failed candidate `i`.
    pub fn refusers(&self, i: usize) -> usize {
        let mut ids: Vec<&str> = self.refused[i]
            .iter()
            .map(|r| r.worker_id.as_str())
            .collect();
        ids.sort_unstable();
        ids.dedup();
        ids.len()
    }

    /// Drops every lease of a worker that left; returns how many.
    pub fn release_worker(&mut self, worker: WorkerKey) -> usize {
        let mut released = 0;
        for leases in &mut self.leases {
            let before = leases.len();
            leases.retain(|l| l.worker != worker);
            released += before - leases.len();
        }
        released
    }

    pub fn in_flight(&self) -> usize {
        self.leases.iter().map(Vec::len).sum()
    }

    /// Fitness of every candidate, in candidate order (only once all are in).
    pub fn fitness(&self) -> Option<Vec<f64>> {
        self.results
            .iter()
            .map(|r| r.as_ref().map(|r| r.fitness))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn lease(task_id: u64, worker: WorkerKey, seconds: u64) -> Lease {
        Lease {
            task_id,
            worker,
            issued: Instant::now(),
            deadline: Instant::now() + Duration::from_secs(seconds),
        }
    }

    #[test]
    fn fresh_candidates_first_then_stragglers_to_other_workers() {
        let t0 = Instant::now();
        let ms = |n: u64| t0 + Duration::from_millis(n);
        let mut g = Generation::new(0, vec![vec![0.0]; 4], vec![vec![1]; 4]);
        assert_eq!(g.pick(1, 2, t0), Some(0));
        g.leases[0].push(lease(1, 1, 60));
        g.leases[1].push(lease(2, 1, 60));
        g.leases[2].push(lease(3, 2, 60));
        g.leases[3].push(lease(4, 3, 60));
        // Nothing is a straggler before any result has come in.
        assert_eq!(g.pick(3, 2, ms(1000)), None);
        assert_eq!(g.next_straggler(2), None);
        g.results[3] = Some(CandidateResult {
            fitness: 0.0,
            episodes: Vec::new(),
        });
        g.leases[3].clear();
        g.durations.push(Duration::from_millis(10));
        // Still running, not yet twice the median: no copies.
        assert_eq!(g.pick(3, 2, ms(5)), None);
        let (_, at) = g.next_straggler(2).unwrap();
        assert!(at >= ms(20) && at < ms(40), "{:?}", at - t0);
        // Stragglers now. Worker 1 gets no second copy of its own tasks, but may copy worker 2's.
        assert_eq!(g.pick(1, 2, ms(50)), Some(2));
        g.leases[2].push(lease(5, 1, 60));
        assert_eq!(g.pick(1, 2, ms(50)), None);
        // At most two copies; a new copy is young again.
        assert_eq!(g.pick(3, 2, ms(50)), Some(0));
        g.leases[0].push(lease(6, 3, 60));
        g.leases[1].push(lease(7, 3, 60));
        assert_eq!(g.pick(4, 2, ms(50)), None);
    }

    #[test]
    fn expired_and_released_leases_free_their_candidates() {
        let mut g = Generation::new(0, vec![vec![0.0]; 2], vec![vec![1]; 2]);
        g.leases[0].push(lease(1, 1, 0));
        g.leases[1].push(lease(2, 2, 60));
        assert_eq!(g.expire(Instant::now() + Duration::from_millis(1)), vec![1]);
        assert_eq!(g.pick(2, 2, Instant::now()), Some(0));
        assert_eq!(g.release_worker(2), 1);
        assert_eq!(g.in_flight(), 0);
    }

    #[test]
    fn episode_seeds_are_shared_per_generation_and_differ_across_generations() {
        assert_eq!(episode_seeds(7, 3, 4), episode_seeds(7, 3, 4));
        assert_ne!(episode_seeds(7, 3, 4), episode_seeds(7, 4, 4));
        assert_ne!(episode_seeds(7, 3, 4), episode_seeds(8, 3, 4));
        assert_eq!(episode_seeds(7, 3, 2), episode_seeds(7, 3, 4)[..2]);
    }
}
