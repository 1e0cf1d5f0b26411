//! The run's state machine, free of networking: hands out tasks under leases, validates results,
//! and, once every candidate of a generation has a result, tells CMA-ES their fitness in candidate
//! order, records the generation and checkpoints (or, for a batch, keeps the results). The gRPC
//! layer only moves messages in and out.

mod dashboard;
pub use dashboard::{BatchGroup, BatchProgress, CheckpointInfo, Dashboard, HistoryPoint, RunInfo};

use super::checkpoint::{Checkpoint, CheckpointWriter};
use super::config::{RunConfig, ServiceConfig};
use super::generation::{
    CandidateResult, Generation, Lease, Opinion, Refusal, UNEVALUABLE_AFTER, Verdict, WorkerKey,
    sampled, verdict,
};
use super::history::{self, GenerationRecord, mean};
use super::plot;
use super::roster::Roster;
use super::search::{BatchConfig, Search};
use crate::cmaes::{CmaEs, Termination};
use anyhow::{Context, Result, bail};
use proto::{EpisodeStats, StatusReply, Task, TaskResult, Welcome};
use std::collections::{HashMap, HashSet};
use std::time::Instant;

/// A worker whose results were rejected this many times in a row is dropped for the run: its
/// stream is closed and its id refused from then on.
pub const REJECTIONS_TO_DROP: u32 = 5;

/// A connected worker and the task ids it holds.
struct WorkerSlot {
    id: String,
    /// Tasks it evaluates at once.
    concurrency: usize,
    /// Tasks it may hold queued beyond those.
    prefetch: usize,
    outstanding: HashSet<u64>,
    /// One of its leases expired and it has not answered since: it gets no new work, so a
    /// stream that takes tasks and never answers holds them for one lease at most.
    overdue: bool,
    rejected_in_a_row: u32,
}

impl WorkerSlot {
    fn idle_slots(&self) -> bool {
        !self.overdue && self.outstanding.len() < self.concurrency
    }
}

/// What became of a submitted result.
#[derive(Debug, PartialEq)]
pub enum Outcome {
    Accepted,
    /// Its candidate already had a result (a duplicate of the tail, or a late one): dropped.
    Duplicate,
    Rejected(String),
    /// Rejected, and the worker's last chance: it is dropped for the run (the reason says why).
    Dropped(String),
}

/// Counters for status, metrics and the operator's page.
#[derive(Default, Clone, Debug, serde::Serialize)]
pub struct Counters {
    pub tasks_issued: u64,
    pub tasks_reissued: u64,
    pub results_accepted: u64,
    pub results_duplicate: u64,
    pub results_rejected: u64,
    pub leases_expired: u64,
    /// Workers that stopped with a WorkerFailure.
    pub workers_failed: u64,
    /// Candidates a second worker confirmed (verification).
    pub results_verified: u64,
}

pub struct Run {
    search: Search,
    service: ServiceConfig,
    generation: Option<Generation>,
    /// Task id -> (generation, candidate, worker), for the current generation only.
    tasks: HashMap<u64, (u64, usize, WorkerKey)>,
    next_task_id: u64,
    workers: HashMap<WorkerKey, WorkerSlot>,
    next_worker: WorkerKey,
    /// Ids of workers dropped for the run, and why.
    dropped: HashMap<String, String>,
    /// Every worker id that joined, and whether it was told that the run finished.
    told: HashMap<String, bool>,
    /// When each worker id that left without being told left (until it comes back).
    left_at: HashMap<String, Instant>,
    /// Workers that stopped on an error of their own, and why (the last few).
    failures: Vec<(String, String)>,
    /// Verification: workers whose results another two contradicted, to be dropped, and why.
    liars: Vec<(WorkerKey, String, String)>,
    /// Verification: a candidate no two workers agreed on (the run ends).
    split: Option<String>,
    /// Streams dropped for the run, and why: their serving loop closes them.
    closed: HashMap<WorkerKey, String>,
    /// Bumped whenever a candidate with a result opens again for other workers (a second
    /// opinion wanted, a dropped liar's results undone), so that idle workers look.
    reopened: u64,
    /// The bundle workers must hold ("" for none); checkpoints name it.
    bundle_sha256: String,
    pub counters: Counters,
    finished: Option<Termination>,
    best_per_generation: Vec<f64>,
    /// What the fitness plot shows of each completed generation.
    curve: Vec<plot::Point>,
    last: Option<GenerationRecord>,
    started: Instant,
    evaluations_at_start: u64,
    writer: Option<CheckpointWriter>,
    /// Every worker id that joined, for the operator's page.
    roster: Roster,
}

impl Run {
    /// A fresh run whose workers evaluate with the bundle of hash `bundle_sha256` ("" for none).
    pub fn new(config: RunConfig, service: ServiceConfig, bundle_sha256: &str) -> Result<Run> {
        anyhow::ensure!(
            config.episodes_per_candidate >= 1,
            "a run needs at least one episode per candidate"
        );
        config.validate()?;
        let es = CmaEs::new(config.x0.clone(), config.sigma0, config.cma.clone())
            .context("creating CMA-ES")?;
        if let Some(path) = &service.history {
            // A fresh run starts a fresh history (and CSV).
            history::remove(path)?;
        }
        let es = Box::new(es);
        let search = Search::Evolve {
            config: Box::new(config),
            es,
        };
        Run::from_parts(search, service, Vec::new(), bundle_sha256)
    }

    /// A batch: its tasks are evaluated once, then the run is finished (nothing is checkpointed).
    pub fn batch(config: BatchConfig, service: ServiceConfig) -> Result<Run> {
        config.validate()?;
        let search = Search::Batch {
            config,
            results: None,
        };
        Run::from_parts(search, service, Vec::new(), "")
    }

    /// The run saved in `checkpoint`, which must be served with the same bundle: checked before
    /// anything (the history) is touched.
    pub fn resume(
        checkpoint: Checkpoint,
        service: ServiceConfig,
        bundle_sha256: &str,
    ) -> Result<Run> {
        checkpoint.run.validate().context("the checkpoint's run")?;
        if checkpoint.bundle_sha256 != bundle_sha256 {
            let name = |s: &str| {
                if s.is_empty() {
                    "no bundle".to_string()
                } else {
                    format!("bundle {s}")
                }
            };
            bail!(
                "the checkpoint's run {:?} was served with {}, this coordinator serves {}: \
                 pass --bundle with the run's own bundle",
                checkpoint.run.run_id,
                name(&checkpoint.bundle_sha256),
                name(bundle_sha256)
            );
        }
        // The history's records give the plot the mean and median of the generations before
        // the resume (the checkpoint keeps only the best).
        let mut records = Vec::new();
        if let Some(path) = &service.history {
            history::truncate_after(path, checkpoint.es.generation())?;
            if path.exists() {
                records = history::read(path)?;
            }
        }
        let search = Search::Evolve {
            config: Box::new(checkpoint.run),
            es: Box::new(checkpoint.es),
        };
        let best = checkpoint.best_per_generation;
        let mut run = Run::from_parts(search, service, best, bundle_sha256)?;
        for record in records {
            if let Some(p) = run
                .curve
                .get_mut((record.generation as usize).wrapping_sub(1))
                .filter(|p| p.generation == record.generation)
            {
                p.mean = record.mean;
                p.median = record.median;
            }
        }
        Ok(run)
    }

    fn from_parts(
        search: Search,
        service: ServiceConfig,
        best: Vec<f64>,
        bundle_sha256: &str,
    ) -> Result<Run> {
        // Generation g's best is best[g - 1]; mean and median come from the history, if any.
        let curve = best
            .iter()
            .enumerate()
            .map(|(i, &best)| plot::Point {
                generation: i as u64 + 1,
                best,
                mean: f64::NAN,
                median: f64::NAN,
            })
            .collect();
        let evaluations_at_start = search.evaluations();
        let evolving = matches!(search, Search::Evolve { .. });
        // A resumed run's checkpoint already holds the generation it resumes from.
        let on_disk = search.generation();
        let mut run = Run {
            writer: (evolving && service.checkpoint.is_some())
                .then(|| CheckpointWriter::new(on_disk)),
            service,
            finished: search.es().and_then(|es| es.stopped().cloned()),
            search,
            generation: None,
            tasks: HashMap::new(),
            next_task_id: 1,
            workers: HashMap::new(),
            next_worker: 1,
            dropped: HashMap::new(),
            told: HashMap::new(),
            left_at: HashMap::new(),
            failures: Vec::new(),
            liars: Vec::new(),
            split: None,
            closed: HashMap::new(),
            reopened: 0,
            bundle_sha256: bundle_sha256.to_string(),
            counters: Counters::default(),
            best_per_generation: best,
            curve,
            last: None,
            started: Instant::now(),
            evaluations_at_start,
            roster: Roster::default(),
        };
        run.start_generation()?;
        Ok(run)
    }

    fn start_generation(&mut self) -> Result<()> {
        self.tasks.clear();
        self.generation = None;
        if self.finished.is_some() {
            return Ok(());
        }
        self.generation = self.search.next_generation()?;
        if let (Some(g), Some(v)) = (self.generation.as_mut(), &self.service.verify) {
            for (c, flag) in g.verify.iter_mut().enumerate() {
                *flag = sampled(v.seed, g.index, c, v.fraction);
            }
        }
        if self.generation.is_none() {
            self.finished = Some(Termination::External(super::search::BATCH_COMPLETE.into()));
        }
        Ok(())
    }

    /// An evolution's configuration (None for a batch).
    pub fn run_config(&self) -> Option<&RunConfig> {
        self.search.run_config()
    }

    /// The optimiser (None for a batch).
    pub fn es(&self) -> Option<&CmaEs> {
        self.search.es()
    }

    /// Generations completed.
    pub fn generations(&self) -> u64 {
        self.search.generation()
    }

    /// A batch's results, every task's episodes in task order, once all are in.
    pub fn batch_results(&self) -> Option<&[Vec<EpisodeStats>]> {
        match &self.search {
            Search::Batch { results, .. } => results.as_deref(),
            Search::Evolve { .. } => None,
        }
    }

    /// What a joining worker is told about the run.
    pub fn welcome(&self) -> Welcome {
        Welcome {
            protocol_version: proto::PROTOCOL_VERSION,
            run_id: self.search.run_id().to_string(),
            objective: self.search.objective().to_string(),
            dimension: self.search.dimension() as u32,
            episodes_per_candidate: self.search.episodes_per_candidate() as u32,
            bundle_sha256: self.bundle_sha256.clone(),
            lease_seconds: self.service.lease.as_secs_f64(),
        }
    }
    pub fn finished(&self) -> Option<&Termination> {
        self.finished.as_ref()
    }
    pub fn best_per_generation(&self) -> &[f64] {
        &self.best_per_generation
    }
    pub fn worker_count(&self) -> usize {
        self.workers.len()
    }

    /// Registers a worker stream; refuses past `max_workers`.
    pub fn join(
        &mut self,
        id: &str,
        concurrency: usize,
        prefetch: usize,
    ) -> Result<WorkerKey, String> {
        if self.workers.len() >= self.service.max_workers {
            return Err(format!(
                "coordinator already has {} workers (the limit)",
                self.workers.len()
            ));
        }
        let key = self.next_worker;
        self.next_worker += 1;
        self.told.insert(id.to_string(), false);
        self.left_at.remove(id);
        self.roster.joined(id);
        self.workers.insert(
            key,
            WorkerSlot {
                id: id.to_string(),
                concurrency,
                prefetch,
                outstanding: HashSet::new(),
                overdue: false,
                rejected_in_a_row: 0,
            },
        );
        Ok(key)
    }

    /// Where worker `id`'s stream comes from, for the operator's page.
    pub fn note_address(&mut self, id: &str, address: std::net::SocketAddr) {
        self.roster.address(id, address.to_string());
    }

    /// A batch whose workers evaluate with the bundle of hash `bundle_sha256`.
    pub fn with_bundle(mut self, bundle_sha256: &str) -> Run {
        self.bundle_sha256 = bundle_sha256.to_string();
        self
    }

    /// The stream `worker` was sent RunFinished.
    pub fn told_finished(&mut self, worker: WorkerKey) {
        if let Some(slot) = self.workers.get(&worker) {
            self.told.insert(slot.id.clone(), true);
        }
    }

    /// Workers that took part, left less than `within` ago without being told that the run
    /// finished, and have not come back (not those dropped, or stopped by an error of their
    /// own): a live one is reconnecting. One that left longer ago is gone.
    pub fn workers_away(&self, within: std::time::Duration) -> usize {
        let connected: HashSet<&str> = self.workers.values().map(|s| s.id.as_str()).collect();
        self.left_at
            .iter()
            .filter(|(id, at)| {
                at.elapsed() < within
                    && self.told.get(*id) == Some(&false)
                    && !connected.contains(id.as_str())
                    && !self.dropped.contains_key(*id)
                    && !self.failures.iter().any(|(f, _)| f == *id)
            })
            .count()
    }

    /// A worker stopped on an error that would recur (its WorkerFailure): logged, and, when no
    /// worker is left connected, said so.
    pub fn worker_failed(&mut self, worker: WorkerKey, reason: &str) {
        let id = self
            .workers
            .get(&worker)
            .map_or("?".to_string(), |s| s.id.clone());
        let reason: String = reason.chars().take(2000).collect();
        tracing::error!(worker = %id, %reason, "worker stopped: it cannot serve this run");
        self.counters.workers_failed += 1;
        self.failures.push((id.clone(), reason.clone()));
        if self.failures.len() > 16 {
            self.failures.remove(0);
        }
        self.leave(worker);
        if self.workers.is_empty() && self.finished.is_none() {
            tracing::error!(
                last_failure = %format!("{id}: {reason}"),
                "no connected worker can serve this run; it waits for one that can"
            );
        }
    }

    /// Changes that other workers must look at: streams dropped, candidates reopened.
    pub fn changes(&self) -> (usize, u64) {
        (self.closed.len(), self.reopened)
    }

    /// Why stream `worker` was dropped for the run, if it was (its serving loop then closes it).
    pub fn closed(&self, worker: WorkerKey) -> Option<&str> {
        self.closed.get(&worker).map(String::as_str)
    }

    /// Why the worker `id` was dropped for this run, if it was.
    pub fn dropped(&self, id: &str) -> Option<&str> {
        self.dropped.get(id).map(String::as_str)
    }

    /// A worker stream ended: its leases go back to the pool.
    pub fn leave(&mut self, worker: WorkerKey) {
        if let Some(slot) = self.workers.remove(&worker) {
            self.roster.left(&slot.id);
            if self.told.get(&slot.id) == Some(&false) {
                self.left_at.insert(slot.id.clone(), Instant::now());
            }
            let released = self
                .generation
                .as_mut()
                .map_or(0, |g| g.release_worker(worker));
            if released > 0 {
                tracing::info!(worker = %slot.id, released, "worker left; its tasks will be re-issued");
            }
        }
    }

    /// New tasks for `worker`: up to its free evaluation slots, and prefetch beyond them only
    /// while no other worker has a free slot, one queue level at a time across workers (else a
    /// generation's candidates pile up on the first workers to ask, and wait there while
    /// others sit idle). The flag says that candidates are left that the others may now take.
    pub fn next_tasks(&mut self, worker: WorkerKey) -> (Vec<Task>, bool) {
        let mut out = Vec::new();
        let others = || self.workers.iter().filter(|(k, _)| **k != worker);
        let others_idle = others().any(|(_, s)| s.idle_slots());
        let shallowest_queue = others()
            .map(|(_, s)| s.outstanding.len().saturating_sub(s.concurrency))
            .min();
        let Some(slot) = self.workers.get_mut(&worker).filter(|s| !s.overdue) else {
            return (out, false);
        };
        let Some(generation) = self.generation.as_mut() else {
            return (out, false);
        };
        let queue = match (others_idle, shallowest_queue) {
            (true, _) => 0,
            (false, Some(q)) => slot.prefetch.min(q + 1),
            (false, None) => slot.prefetch,
        };
        let limit = slot.concurrency + queue;
        let now = Instant::now();
        while slot.outstanding.len() < limit {
            let Some(candidate) = generation.pick(worker, self.service.max_copies, now) else {
                break;
            };
            let task_id = self.next_task_id;
            self.next_task_id += 1;
            if generation.issued[candidate] > 0 {
                self.counters.tasks_reissued += 1;
            }
            generation.issued[candidate] += 1;
            generation.leases[candidate].push(Lease {
                task_id,
                worker,
                issued: now,
                deadline: now + self.service.lease,
            });
            self.tasks
                .insert(task_id, (generation.index, candidate, worker));
            slot.outstanding.insert(task_id);
            self.counters.tasks_issued += 1;
            out.push(Task {
                task_id,
                run_id: self.search.run_id().to_string(),
                generation: generation.index,
                candidate: candidate as u32,
                parameters: generation.candidates[candidate].clone(),
                episode_seeds: generation.seeds[candidate].clone(),
            });
        }
        let unissued = generation
            .leases
            .iter()
            .zip(&generation.results)
            .any(|(l, r)| l.is_empty() && r.is_none());
        let nudge = !out.is_empty() && !others_idle && unissued;
        (out, nudge)
    }

    /// Drops leases past their deadline and marks the stragglers due by `now`; true if idle
    /// workers should look for work again.
    pub fn expire_leases(&mut self, now: Instant) -> bool {
        let Some(g) = self.generation.as_mut() else {
            return false;
        };
        let late = g.expire(now);
        let expired = late.len();
        self.counters.leases_expired += expired as u64;
        if expired > 0 {
            tracing::warn!(expired, "leases missed their deadline; re-issuing");
        }
        for key in late {
            let Some(slot) = self.workers.get_mut(&key) else {
                continue;
            };
            self.roster.lease_expired(&slot.id);
            if !slot.overdue {
                slot.overdue = true;
                tracing::warn!(worker = %slot.id, "worker missed a lease; no new work until it answers");
            }
        }
        let mut nudged = false;
        while let Some((i, at)) = g.next_straggler(self.service.max_copies)
            && at <= now
        {
            g.nudged[i] = true;
            nudged = true;
        }
        expired > 0 || nudged
    }

    /// When to call `expire_leases` next: the earliest lease deadline or straggler.
    pub fn next_deadline(&self) -> Option<Instant> {
        let g = self.generation.as_ref()?;
        let deadline = g.leases.iter().flatten().map(|l| l.deadline).min();
        let straggler = g.next_straggler(self.service.max_copies).map(|(_, t)| t);
        deadline.into_iter().chain(straggler).min()
    }

    /// Tasks `worker` holds whose results have not come back.
    pub fn outstanding(&self, worker: WorkerKey) -> usize {
        self.workers.get(&worker).map_or(0, |s| s.outstanding.len())
    }

    /// Validates and records a result. Completing the generation triggers tell(), the history
    /// record and the checkpoint; an error there is returned (the run cannot continue safely).
    pub fn submit(&mut self, worker: WorkerKey, result: &TaskResult) -> Result<Outcome> {
        let was_outstanding = self.workers.get_mut(&worker).is_some_and(|slot| {
            // Any answer shows the worker is alive again.
            slot.overdue = false;
            slot.outstanding.remove(&result.task_id)
        });
        let outcome = self.check(worker, result, was_outstanding);
        if let Some(slot) = self.workers.get(&worker) {
            let steps = result.episodes.iter().map(|e| e.steps).sum();
            match &outcome {
                Outcome::Accepted => self.roster.answered(&slot.id, steps, false),
                Outcome::Duplicate => self.roster.answered(&slot.id, steps, true),
                Outcome::Rejected(why) | Outcome::Dropped(why) => {
                    self.roster.rejected(&slot.id, why)
                }
            }
        }
        let Outcome::Rejected(reason) = outcome else {
            if let Some(slot) = self.workers.get_mut(&worker) {
                slot.rejected_in_a_row = 0;
            }
            match outcome {
                Outcome::Accepted => self.counters.results_accepted += 1,
                _ => self.counters.results_duplicate += 1,
            }
            if let Some(split) = self.split.take() {
                bail!("verification failed: {split}");
            }
            for (key, id, why) in std::mem::take(&mut self.liars) {
                // What it alone vouched for in this generation is evaluated again.
                if let Some(g) = self.generation.as_mut() {
                    for c in 0..g.opinions.len() {
                        let before = g.opinions[c].len();
                        g.opinions[c].retain(|o| o.worker != key);
                        if g.opinions[c].len() < before
                            && g.results[c].is_some()
                            && g.opinions[c].is_empty()
                        {
                            g.results[c] = None;
                            g.remaining += 1;
                        }
                    }
                }
                self.drop_worker(key, id, why);
            }
            if outcome == Outcome::Accepted
                && self.generation.as_ref().is_some_and(|g| g.remaining == 0)
            {
                match self.unverified_new_best() {
                    Some(best) => {
                        let g = self.generation.as_mut().expect("checked above");
                        g.verify[best] = true;
                        g.results[best] = None;
                        g.remaining = 1;
                        self.reopened += 1;
                    }
                    None => self.complete_generation()?,
                }
            }
            return Ok(outcome);
        };
        self.counters.results_rejected += 1;
        let Some(slot) = self.workers.get_mut(&worker) else {
            return Ok(Outcome::Rejected(reason));
        };
        slot.rejected_in_a_row += 1;
        let (worker_id, in_a_row) = (slot.id.clone(), slot.rejected_in_a_row);
        tracing::warn!(worker = %worker_id, task = result.task_id, %reason, in_a_row, "result rejected");
        // Its candidate goes back to the pool now rather than at the lease's deadline, for
        // another worker: never straight back to this one.
        if let (Some(&(_, candidate, owner)), Some(g)) =
            (self.tasks.get(&result.task_id), self.generation.as_mut())
            && owner == worker
        {
            g.leases[candidate].retain(|l| l.task_id != result.task_id);
            g.refused[candidate].push(Refusal {
                worker,
                worker_id: worker_id.clone(),
                reason: reason.clone(),
            });
            self.settle(candidate)?;
        }
        if in_a_row < REJECTIONS_TO_DROP {
            return Ok(Outcome::Rejected(reason));
        }
        let why = format!(
            "dropped from run {}: its last {in_a_row} results were rejected (the last: {reason})",
            self.search.run_id()
        );
        self.drop_worker(worker, worker_id, why.clone());
        Ok(Outcome::Dropped(why))
    }

    /// Drops a worker for the run: its id is refused from now on, its stream is closed and its
    /// leases go back to the pool.
    fn drop_worker(&mut self, worker: WorkerKey, id: String, why: String) {
        tracing::warn!(worker = %id, reason = %why, "worker dropped");
        self.dropped.insert(id, why.clone());
        self.closed.insert(worker, why);
        self.leave(worker);
    }

    /// A candidate that UNEVALUABLE_AFTER workers failed ends the run; one that every connected
    /// worker failed waits for another, and the log says so once.
    fn settle(&mut self, candidate: usize) -> Result<()> {
        let Some(g) = self.generation.as_mut() else {
            return Ok(());
        };
        if g.refusers(candidate) >= UNEVALUABLE_AFTER {
            let reasons: Vec<String> = g.refused[candidate]
                .iter()
                .map(|r| format!("{}: {}", r.worker_id, r.reason))
                .collect();
            bail!(
                "candidate {candidate} of generation {} could not be evaluated: {} different \
                 workers' results were rejected ({})",
                g.index,
                g.refusers(candidate),
                reasons.join("; ")
            );
        }
        let everyone = self
            .workers
            .keys()
            .all(|k| g.refused[candidate].iter().any(|r| r.worker == *k));
        if everyone && !g.stranded[candidate] {
            g.stranded[candidate] = true;
            tracing::warn!(
                candidate,
                generation = g.index,
                workers = self.workers.len(),
                "every connected worker failed this candidate; it waits for another worker"
            );
        }
        Ok(())
    }

    fn check(&mut self, worker: WorkerKey, result: &TaskResult, was_outstanding: bool) -> Outcome {
        let Some(generation) = self.generation.as_mut() else {
            // Work still in flight when the run ended is simply no longer needed.
            if was_outstanding {
                return Outcome::Duplicate;
            }
            return Outcome::Rejected("the run has finished".into());
        };
        if result.generation < generation.index && was_outstanding {
            // A duplicate of an earlier generation's tail, finished after the generation was.
            return Outcome::Duplicate;
        }
        if result.generation < generation.index {
            return Outcome::Rejected(format!(
                "stale generation {} (current is {})",
                result.generation, generation.index
            ));
        }
        let Some(&(task_generation, candidate, task_worker)) = self.tasks.get(&result.task_id)
        else {
            return Outcome::Rejected(format!("unknown task id {}", result.task_id));
        };
        if task_worker != worker {
            return Outcome::Rejected(format!(
                "task {} was not issued to this worker",
                result.task_id
            ));
        }
        if result.generation != task_generation || result.candidate as usize != candidate {
            return Outcome::Rejected(format!(
                "task {} is generation {task_generation} candidate {candidate}, result says \
                 generation {} candidate {}",
                result.task_id, result.generation, result.candidate
            ));
        }
        if let Err(reason) = validate_episodes(result, &generation.seeds[candidate]) {
            return Outcome::Rejected(reason);
        }
        if generation.results[candidate].is_some() {
            return Outcome::Duplicate;
        }
        // The fitness is recomputed here rather than trusted, in one fixed order.
        let Some(fitness) = mean(result.episodes.iter().map(|e| e.episode_return)) else {
            return Outcome::Rejected(format!(
                "the mean of the {} episode returns is not a finite number",
                result.episodes.len()
            ));
        };
        if generation.opinions[candidate]
            .iter()
            .any(|o| o.worker == worker)
        {
            return Outcome::Duplicate;
        }
        if let Some(lease) = generation.leases[candidate]
            .iter()
            .find(|l| l.task_id == result.task_id)
        {
            generation.durations.push(lease.issued.elapsed());
        }
        generation.leases[candidate].clear();
        let worker_id = self
            .workers
            .get(&worker)
            .map_or("?".into(), |s| s.id.clone());
        generation.opinions[candidate].push(Opinion {
            worker,
            worker_id,
            result: CandidateResult {
                fitness,
                episodes: result.episodes.clone(),
            },
        });
        let opinions = &generation.opinions[candidate];
        let winner = if !generation.verify[candidate] {
            0
        } else {
            match verdict(opinions) {
                Verdict::Wait => {
                    self.reopened += 1;
                    return Outcome::Accepted;
                }
                Verdict::Split => {
                    let said: Vec<String> = opinions
                        .iter()
                        .map(|o| format!("{}: {}", o.worker_id, o.result.fitness))
                        .collect();
                    self.split = Some(format!(
                        "candidate {candidate} of generation {}: {} workers returned {} different \
                         results ({}); are they on different CPU types?",
                        generation.index,
                        opinions.len(),
                        opinions.len(),
                        said.join(", ")
                    ));
                    return Outcome::Accepted;
                }
                Verdict::Settled { winner, liars } => {
                    let truth = &opinions[winner];
                    for k in liars {
                        let liar = &opinions[k];
                        self.liars.push((
                            liar.worker,
                            liar.worker_id.clone(),
                            format!(
                                "dropped from run {}: its result for generation {} candidate \
                                 {candidate} (fitness {}) differs from {}'s ({}) bit for bit",
                                self.search.run_id(),
                                generation.index,
                                liar.result.fitness,
                                truth.worker_id,
                                truth.result.fitness
                            ),
                        ));
                    }
                    self.counters.results_verified += 1;
                    winner
                }
            }
        };
        generation.results[candidate] = Some(generation.opinions[candidate][winner].result.clone());
        generation.remaining -= 1;
        Outcome::Accepted
    }

    /// With verification on, the generation's best, once every candidate has a result, when it
    /// is a new best ever and only one worker has vouched for it: it waits for a second.
    fn unverified_new_best(&self) -> Option<usize> {
        self.service.verify.as_ref()?;
        let g = self.generation.as_ref()?;
        let fitness = g.fitness()?;
        let direction = match self.search.maximize() {
            true => crate::cmaes::Direction::Maximize,
            false => crate::cmaes::Direction::Minimize,
        };
        let better = |a: f64, b: f64| direction.better(a, b);
        let best =
            (0..fitness.len()).reduce(|a, b| if better(fitness[b], fitness[a]) { b } else { a })?;
        let best_ever = self.search.es().and_then(|es| es.best()).map(|b| b.1);
        let new_best = best_ever.is_none_or(|e| better(fitness[best], e));
        (new_best && g.opinions[best].len() < 2).then_some(best)
    }

    fn complete_generation(&mut self) -> Result<()> {
        let generation = self.generation.take().expect("checked by caller");
        let fitness = generation.fitness().expect("all results are in");
        let maximize = self.search.maximize();
        let (best, mean, median, worst) = history::summarise(&fitness, maximize);
        let seconds = generation.started.elapsed().as_secs_f64();
        self.finished = self.search.tell(generation, &fitness)?;
        self.best_per_generation.push(best);
        self.curve.push(plot::Point {
            generation: self.search.generation(),
            best,
            mean,
            median,
        });
        let es = self.search.es();
        let record = GenerationRecord {
            generation: self.search.generation(),
            evaluations: self.search.evaluations(),
            population: fitness.len(),
            best,
            mean,
            median,
            worst,
            best_ever: es.and_then(|es| es.best()).map_or(best, |b| b.1),
            sigma: es.map_or(0.0, |es| es.sigma()),
            restarts: es.map_or(0, |es| es.restarts()),
            seconds,
        };
        tracing::info!(
            generation = record.generation,
            best = record.best,
            median = record.median,
            sigma = record.sigma,
            seconds = record.seconds,
            "generation complete"
        );
        if let Some(t) = &self.finished {
            let c = &self.counters;
            tracing::info!(
                termination = %t,
                generations = record.generation,
                tasks_issued = c.tasks_issued,
                results_verified = c.results_verified,
                "run finished"
            );
        }
        if es.is_some() {
            self.record(&record, maximize)?;
        }
        self.last = Some(record);
        self.start_generation()
    }

    /// An evolution's generation goes to the checkpoint, the history and the plot.
    fn record(&self, record: &GenerationRecord, maximize: bool) -> Result<()> {
        let due = record
            .generation
            .is_multiple_of(self.service.checkpoint_every.max(1));
        // Written in the background; only the last one is waited for, so that the next
        // generation goes out without waiting for the disk.
        if self.finished.is_some() {
            self.write_checkpoint()?;
        } else if due {
            self.queue_checkpoint()?;
        }
        if let Some(path) = &self.service.history {
            history::append(path, record)?;
        }
        if let Some(path) = &self.service.plot {
            let every = self.service.plot_every.max(1);
            let due = record.generation.is_multiple_of(every) || self.finished.is_some();
            let chart = plot::Chart {
                run_id: self.search.run_id(),
                maximize,
                points: &self.curve,
            };
            if due && let Err(e) = plot::draw(path, &chart) {
                tracing::warn!(error = %e, "could not draw the fitness plot");
            }
        }
        Ok(())
    }

    /// Hands the current state to the checkpoint writer (written in the background).
    /// A partial generation need not be saved: after a resume it is redone identically.
    fn queue_checkpoint(&self) -> Result<()> {
        let (Some(path), Some(writer), Search::Evolve { config, es }) =
            (&self.service.checkpoint, &self.writer, &self.search)
        else {
            return Ok(());
        };
        let cp = Checkpoint::new(
            (**config).clone(),
            (**es).clone(),
            self.best_per_generation.clone(),
            &self.bundle_sha256,
        );
        writer.submit(path, cp)
    }

    /// Writes the current state and waits until it is on disk (end of run, shutdown).
    pub fn write_checkpoint(&self) -> Result<()> {
        self.queue_checkpoint()?;
        match &self.writer {
            Some(w) => w.flush(),
            None => Ok(()),
        }
    }

    /// Ends the run from outside (shutdown); the next generation is not started.
    pub fn stop(&mut self, reason: &str) {
        if self.finished.is_none() {
            self.finished = Some(Termination::External(reason.into()));
        }
        self.generation = None;
    }

    pub fn status(&self) -> StatusReply {
        let elapsed = self.started.elapsed().as_secs_f64().max(1e-9);
        let last = self.last.as_ref();
        let es = self.search.es();
        // A batch is one long generation: its progress is the tasks done so far.
        let partial = match (&self.search, &self.generation) {
            (Search::Batch { .. }, Some(g)) => (g.results.len() - g.remaining) as u64,
            _ => 0,
        };
        let evaluations = self.search.evaluations() + partial;
        StatusReply {
            run_id: self.search.run_id().to_string(),
            objective: self.search.objective().to_string(),
            dimension: self.search.dimension() as u32,
            population: self.search.population() as u32,
            generation: self.search.generation(),
            best_fitness: last.map_or(f64::NAN, |r| r.best),
            mean_fitness: last.map_or(f64::NAN, |r| r.mean),
            median_fitness: last.map_or(f64::NAN, |r| r.median),
            best_ever_fitness: es
                .and_then(|es| es.best())
                .map_or(last.map_or(f64::NAN, |r| r.best), |b| b.1),
            sigma: es.map_or(f64::NAN, |es| es.sigma()),
            workers_connected: self.workers.len() as u32,
            evaluations_per_second: (evaluations - self.evaluations_at_start) as f64 / elapsed,
            tasks_in_flight: self.generation.as_ref().map_or(0, |g| g.in_flight()) as u32,
            evaluations,
            results_rejected: self.counters.results_rejected,
            results_duplicate: self.counters.results_duplicate,
            tasks_reissued: self.counters.tasks_reissued,
            finished: self.finished.is_some(),
            termination: self
                .finished
                .as_ref()
                .map_or(String::new(), |t| t.name().to_string()),
            restarts: es.map_or(0, |es| es.restarts()),
            checkpointed_generation: self.writer.as_ref().map_or(0, |w| w.written()),
        }
    }
}

/// One entry per episode seed, in order, with finite numbers.
fn validate_episodes(result: &TaskResult, seeds: &[u64]) -> Result<(), String> {
    if result.episodes.len() != seeds.len() {
        return Err(format!(
            "{} episodes, expected {}",
            result.episodes.len(),
            seeds.len()
        ));
    }
    for (i, (e, seed)) in result.episodes.iter().zip(seeds).enumerate() {
        if e.seed != *seed {
            return Err(format!("episode {i} has seed {}, expected {seed}", e.seed));
        }
        if !e.episode_return.is_finite() {
            return Err(format!(
                "episode {i} return is not finite ({})",
                e.episode_return
            ));
        }
        if let Some((name, v)) = e.metrics.iter().find(|(_, v)| !v.is_finite()) {
            return Err(format!("episode {i} metric {name:?} is not finite ({v})"));
        }
    }
    if !result.mean_return.is_finite() {
        return Err(format!(
            "mean return is not finite ({})",
            result.mean_return
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cmaes::Options;

    /// A 3-D sphere run of population `lambda`.
    fn sphere(lambda: usize) -> RunConfig {
        RunConfig {
            sigma0: 1.0,
            cma: Options {
                population: Some(lambda),
                ..Options::default()
            },
            ..RunConfig::sphere(3)
        }
    }

    fn run(lambda: usize) -> Run {
        Run::new(sphere(lambda), ServiceConfig::default(), "").unwrap()
    }

    fn nan_result(t: &Task) -> TaskResult {
        crate::client::constant_result(t, f64::NAN)
    }

    #[test]
    fn returns_near_the_largest_number_are_a_fitness_not_the_end_of_the_run() {
        // Two episodes returning 1e308 each: their sum overflows, their mean does not.
        let config = RunConfig {
            episodes_per_candidate: 2,
            ..sphere(2)
        };
        let mut r = Run::new(config, ServiceConfig::default(), "").unwrap();
        let w = r.join("w", 2, 0).unwrap();
        let (tasks, _) = r.next_tasks(w);
        assert_eq!(mean([1e308, 1e308].into_iter()), Some(1e308));
        assert_eq!(mean([1.0, 2.0].into_iter()), Some(1.5));
        assert_eq!(
            mean([f64::MAX, f64::MAX, -1.0].into_iter()).map(f64::is_finite),
            Some(true)
        );
        let one = r.submit(w, &crate::client::constant_result(&tasks[0], 1e308));
        assert_eq!(one.unwrap(), Outcome::Accepted);
        let two = r.submit(w, &crate::client::constant_result(&tasks[1], -1e308));
        assert_eq!(two.unwrap(), Outcome::Accepted);
        assert_eq!(r.generations(), 1);
        assert!(r.finished().is_none());
    }

    #[test]
    fn a_rejected_candidate_goes_to_another_worker_and_a_worker_rejected_five_times_is_dropped() {
        let mut r = run(8);
        let bad = r.join("bad", 1, 0).unwrap();
        let good = r.join("good", 1, 0).unwrap();
        let (first, _) = r.next_tasks(bad);
        assert!(matches!(
            r.submit(bad, &nan_result(&first[0])).unwrap(),
            Outcome::Rejected(_)
        ));
        // The candidate it failed goes to the other worker, not back to it.
        let (to_bad, _) = r.next_tasks(bad);
        assert_ne!(to_bad[0].candidate, first[0].candidate);
        let (to_good, _) = r.next_tasks(good);
        assert_eq!(to_good[0].candidate, first[0].candidate);
        let mut last = to_bad;
        for i in 2..=REJECTIONS_TO_DROP {
            let outcome = r.submit(bad, &nan_result(&last[0])).unwrap();
            if i < REJECTIONS_TO_DROP {
                assert!(matches!(outcome, Outcome::Rejected(_)), "{outcome:?}");
                last = r.next_tasks(bad).0;
            } else {
                let Outcome::Dropped(why) = outcome else {
                    panic!("{outcome:?}")
                };
                assert!(why.contains("last 5 results were rejected"), "{why}");
            }
        }
        assert_eq!(r.worker_count(), 1);
        assert!(r.dropped("bad").is_some_and(|w| w.contains("not finite")));
        assert!(r.dropped("good").is_none());
    }

    #[test]
    fn a_candidate_three_workers_fail_ends_the_run_naming_it() {
        // Candidate 0 goes to each worker in turn (the others are held elsewhere).
        let mut r = run(4);
        let keys: Vec<_> = ["a", "b", "c"]
            .iter()
            .map(|id| r.join(id, 1, 0).unwrap())
            .collect();
        let mut outcome = Ok(Outcome::Accepted);
        for &w in &keys {
            let g = r.generation.as_mut().unwrap();
            // Everything but candidate 0 is done already, so candidate 0 is what is open.
            for c in 1..4 {
                g.leases[c].push(Lease {
                    task_id: 0,
                    worker: 0,
                    issued: Instant::now(),
                    deadline: Instant::now() + std::time::Duration::from_secs(60),
                });
            }
            let (tasks, _) = r.next_tasks(w);
            assert_eq!(tasks[0].candidate, 0);
            outcome = r.submit(w, &nan_result(&tasks[0]));
        }
        let e = format!("{:#}", outcome.unwrap_err());
        assert!(
            e.contains("candidate 0 of generation 0 could not be evaluated"),
            "{e}"
        );
        assert!(e.contains("a: episode 0 return is not finite"), "{e}");
        assert!(e.contains("c: "), "{e}");
    }

    #[test]
    fn a_worker_past_its_lease_gets_no_new_work_until_it_answers() {
        let service = ServiceConfig {
            lease: std::time::Duration::from_millis(1),
            ..ServiceConfig::default()
        };
        let mut r = Run::new(sphere(6), service, "").unwrap();
        let silent = r.join("silent", 2, 0).unwrap();
        let (held, _) = r.next_tasks(silent);
        assert_eq!(held.len(), 2);
        std::thread::sleep(std::time::Duration::from_millis(5));
        assert!(r.expire_leases(Instant::now()));
        // Its two tasks are free again; it gets none of them, or anything else.
        let honest = r.join("honest", 6, 0).unwrap();
        assert_eq!(r.next_tasks(silent).0.len(), 0);
        let (tasks, _) = r.next_tasks(honest);
        assert_eq!(tasks.len(), 6);
        // A late answer (a duplicate now) lets it back in.
        let late = crate::client::constant_result(&held[0], 1.0);
        let on_time = crate::client::constant_result(&tasks[0], 1.0);
        assert_eq!(r.submit(honest, &on_time).unwrap(), Outcome::Accepted);
        let _ = r.submit(silent, &late).unwrap();
        assert!(!r.workers[&silent].overdue);
    }

    #[test]
    fn a_start_that_overflows_the_candidates_is_refused_at_once() {
        let config = RunConfig {
            sigma0: 1e308,
            ..RunConfig::sphere(10)
        };
        let e = Run::new(config, ServiceConfig::default(), "")
            .err()
            .unwrap();
        let e = format!("{e:#}");
        assert!(
            e.contains("drawing generation 0") && e.contains("sigma0"),
            "{e}"
        );
    }

    #[test]
    fn verification_settles_on_two_equal_results_and_drops_the_one_that_differs() {
        let service = ServiceConfig {
            verify: Some(super::super::config::Verification {
                fraction: 1.0,
                seed: 1,
            }),
            ..ServiceConfig::default()
        };
        let mut r = Run::new(sphere(2), service, "").unwrap();
        let liar = r.join("liar", 1, 0).unwrap();
        let a = r.join("a", 1, 0).unwrap();
        let b = r.join("b", 1, 0).unwrap();
        let truth = |t: &Task| crate::client::constant_result(t, 7.0);
        let lie = |t: &Task| crate::client::constant_result(t, 0.0);
        let t = r.next_tasks(liar).0.remove(0);
        assert_eq!(r.submit(liar, &lie(&t)).unwrap(), Outcome::Accepted);
        // Its candidate now waits for a second opinion, which the liar is not asked for.
        let second = r.next_tasks(a).0.remove(0);
        assert_eq!(second.candidate, t.candidate);
        assert_eq!(r.submit(a, &truth(&second)).unwrap(), Outcome::Accepted);
        let third = r.next_tasks(b).0.remove(0);
        assert_eq!(third.candidate, t.candidate);
        assert_eq!(r.submit(b, &truth(&third)).unwrap(), Outcome::Accepted);
        assert!(
            r.dropped("liar")
                .is_some_and(|w| w.contains("differs from a's"))
        );
        assert!(r.closed(liar).is_some());
        assert_eq!(r.counters.results_verified, 1);
        let g = r.generation.as_ref().unwrap();
        assert_eq!(
            g.results[t.candidate as usize].as_ref().unwrap().fitness,
            7.0
        );
        assert_eq!(
            verdict(&g.opinions[t.candidate as usize]),
            Verdict::Settled {
                winner: 0,
                liars: vec![]
            }
        );
    }

    #[test]
    fn prefetch_waits_until_every_worker_has_work() {
        let mut r = run(4);
        let a = r.join("a", 1, 2).unwrap();
        let b = r.join("b", 1, 2).unwrap();
        // a asks first while b is idle: one task, no prefetch yet.
        let (tasks, nudge) = r.next_tasks(a);
        assert_eq!((tasks.len(), nudge), (1, false));
        // b takes the last free slot and queues one; one candidate is left: a is nudged.
        let (tasks, nudge) = r.next_tasks(b);
        assert_eq!((tasks.len(), nudge), (2, true));
        // a queues the last one; b, already a level deeper, gets nothing more.
        let (tasks, nudge) = r.next_tasks(a);
        assert_eq!((tasks.len(), nudge), (1, false));
        assert_eq!(r.next_tasks(b).0.len(), 0);
    }

    #[test]
    fn a_batch_hands_out_each_tasks_own_episodes_and_keeps_results_in_task_order() {
        use crate::service::search::{BATCH_COMPLETE, BatchTask};
        let tasks = (0..3)
            .map(|i| BatchTask {
                parameters: vec![i as f64; 2],
                episode_seeds: (0..=i).map(|k| 10 * i + k).collect(),
                label: String::new(),
            })
            .collect();
        let batch = BatchConfig {
            run_id: "b".into(),
            objective: "anything".into(),
            tasks,
        };
        let mut r = Run::batch(batch, ServiceConfig::default()).unwrap();
        assert_eq!(r.welcome().episodes_per_candidate, 3);
        let w = r.join("w", 3, 0).unwrap();
        let (issued, _) = r.next_tasks(w);
        assert_eq!(issued.len(), 3);
        assert_eq!(issued[2].episode_seeds, vec![20, 21, 22]);
        // Another task's seeds are not this task's episodes.
        let mut wrong = crate::client::constant_result(&issued[1], 1.0);
        wrong.episodes[0].seed = 0;
        assert!(matches!(r.submit(w, &wrong).unwrap(), Outcome::Rejected(_)));
        for t in issued.iter().rev() {
            assert_eq!(
                r.submit(w, &crate::client::constant_result(t, t.candidate as f64))
                    .unwrap(),
                Outcome::Accepted
            );
        }
        // The rejected task went back to the pool and is handed out again.
        let (again, _) = r.next_tasks(w);
        assert!(again.is_empty(), "task 1 was accepted after its rejection");
        assert_eq!(r.finished().map(|t| t.name()), Some(BATCH_COMPLETE));
        let results = r.batch_results().unwrap();
        let seeds: Vec<Vec<u64>> = results
            .iter()
            .map(|eps| eps.iter().map(|e| e.seed).collect())
            .collect();
        assert_eq!(seeds, vec![vec![0], vec![10, 11], vec![20, 21, 22]]);
        assert_eq!(results[2][0].episode_return, 2.0);
        assert_eq!(r.status().evaluations, 3);
    }

    #[test]
    fn the_dashboard_counts_a_batch_as_it_goes_and_names_each_worker() {
        use crate::service::search::BatchTask;
        let tasks = (0..4)
            .map(|i| BatchTask {
                parameters: vec![0.0; 2],
                episode_seeds: vec![2 * i, 2 * i + 1],
                label: if i < 2 { "a" } else { "b" }.into(),
            })
            .collect();
        let batch = BatchConfig {
            run_id: "b".into(),
            objective: "anything".into(),
            tasks,
        };
        let mut r = Run::batch(batch, ServiceConfig::default()).unwrap();
        assert_eq!(r.dashboard().run.eta_seconds, None, "no result yet");
        let w = r.join("w", 1, 0).unwrap();
        let (issued, _) = r.next_tasks(w);
        std::thread::sleep(std::time::Duration::from_millis(5));
        let nan = crate::client::constant_result(&issued[0], f64::NAN);
        assert!(matches!(r.submit(w, &nan).unwrap(), Outcome::Rejected(_)));
        let (issued, _) = r.next_tasks(w);
        r.submit(w, &crate::client::constant_result(&issued[0], 1.0))
            .unwrap();
        let d = r.dashboard();
        let b = d.batch.unwrap();
        assert_eq!((b.episodes_done, b.episodes), (2, 8));
        assert_eq!(
            b.groups
                .iter()
                .map(|g| (g.label.as_str(), g.episodes_done, g.episodes))
                .collect::<Vec<_>>(),
            vec![("a", 2, 4), ("b", 0, 4)]
        );
        // One of four tasks done: three more at that rate.
        let eta = d.run.eta_seconds.unwrap();
        assert!(
            eta > 2.0 * d.run.elapsed_seconds,
            "{eta} after {}",
            d.run.elapsed_seconds
        );
        let row = &d.workers[0];
        assert_eq!((row.id.as_str(), row.tasks_done, row.rejected), ("w", 1, 1));
        assert!(
            row.connected
                && row
                    .last_rejection
                    .as_deref()
                    .unwrap()
                    .contains("not finite")
        );
        r.leave(w);
        assert!(!r.dashboard().workers[0].connected);
    }

    #[test]
    fn a_batch_without_tasks_or_with_uneven_vectors_is_refused() {
        use crate::service::search::BatchTask;
        let task = |n: usize| BatchTask {
            parameters: vec![0.0; n],
            episode_seeds: vec![1],
            label: String::new(),
        };
        let batch = |tasks| BatchConfig {
            run_id: "b".into(),
            objective: "o".into(),
            tasks,
        };
        let e = Run::batch(batch(vec![]), ServiceConfig::default())
            .err()
            .unwrap();
        assert!(e.to_string().contains("no tasks"), "{e}");
        let e = Run::batch(batch(vec![task(2), task(3)]), ServiceConfig::default())
            .err()
            .unwrap();
        assert!(e.to_string().contains("task 1 has 3 parameters"), "{e}");
    }
}
