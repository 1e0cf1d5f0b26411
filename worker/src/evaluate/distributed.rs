//! The benchmark spread over workers: the episodes become a coordinator batch (one task per
//! chunk of episodes, every task with the same controller), any driving worker that connects
//! drives them, and the tables are built from the episodes that come back exactly as from
//! episodes driven here.
//!
//! A task's episode seeds name benchmark episodes ([`episode_seed`]); each result carries the
//! episode's whole summary and path in `EpisodeStats.detail` ([`EpisodeDetail`]), so the report,
//! pictures included, is the one a local evaluation writes.

use super::{Evaluation, EvaluationOptions};
use crate::evaluator::spawn_local_workers;
use anyhow::{Context, Result, bail, ensure};
use coordinator::client::{ClientTls, ConnectOptions};
use coordinator::service::{BatchConfig, BatchTask};
use coordinator::{Coordinator, ServiceConfig};
use model::Bundle;
use serde::{Deserialize, Serialize};
use sim::EpisodeSummary;
use sim::benchmark::{self, BenchmarkEpisode, Condition, Task};
use sim::geom::Vec2;
use std::sync::Arc;
use std::time::Duration;

/// The objective of a benchmark batch: its episode seeds are [`episode_seed`]s.
pub const BENCHMARK_OBJECTIVE: &str = "benchmark:corl2017";

/// The objective of a benchmark batch driven with a speed governor at `governor_kmh`
/// ([`crate::rollout::DriveOptions::governor_kmh`]): [`BENCHMARK_OBJECTIVE`] without one.
pub fn benchmark_objective(governor_kmh: Option<f32>) -> String {
    match governor_kmh {
        None => BENCHMARK_OBJECTIVE.to_string(),
        Some(g) => format!("{BENCHMARK_OBJECTIVE},governor={g}"),
    }
}

/// The governor a benchmark objective names (None: none), or None for any other objective.
pub fn read_benchmark_objective(objective: &str) -> Option<Result<Option<f32>>> {
    let rest = objective.strip_prefix(BENCHMARK_OBJECTIVE)?;
    if rest.is_empty() {
        return Some(Ok(None));
    }
    Some(
        match rest.strip_prefix(",governor=").map(str::parse::<f32>) {
            Some(Ok(g)) if g.is_finite() && g > 0.0 => Ok(Some(g)),
            _ => Err(anyhow::anyhow!(
                "objective '{objective}': after '{BENCHMARK_OBJECTIVE}' only ',governor=L' (L a positive number of km/h) may follow"
            )),
        },
    )
}

/// Names a benchmark episode in one u64: its task, its condition and its index in
/// `benchmark::episodes(task, condition)`, 16 bits each.
pub fn episode_seed(task: Task, condition: Condition, index: usize) -> u64 {
    let t = Task::ALL.iter().position(|&x| x == task).expect("in ALL") as u64;
    let c = Condition::ALL
        .iter()
        .position(|&x| x == condition)
        .expect("in ALL") as u64;
    (t << 32) | (c << 16) | index as u64
}

/// The benchmark episode an [`episode_seed`] names; a seed that names none is an error.
pub fn episode_from_seed(seed: u64) -> Result<BenchmarkEpisode> {
    let (t, c, i) = (seed >> 32, (seed >> 16) & 0xffff, seed & 0xffff);
    let (Some(&task), Some(&condition)) =
        (Task::ALL.get(t as usize), Condition::ALL.get(c as usize))
    else {
        bail!("episode seed {seed:#x} names no benchmark task and condition");
    };
    let all = benchmark::episodes(task, condition);
    let n = all.len();
    all.into_iter().nth(i as usize).with_context(|| {
        format!(
            "episode seed {seed:#x} names episode {i} of {} / {}, which has {n}",
            task.name(),
            condition.name()
        )
    })
}

/// What a worker sends back of a benchmark episode, beyond the coordinator's numbers.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeDetail {
    pub summary: EpisodeSummary,
    pub trajectory: Vec<Vec2>,
}

impl EpisodeDetail {
    pub fn to_bytes(&self) -> Vec<u8> {
        postcard::to_stdvec(self).expect("an episode detail always serialises")
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<EpisodeDetail> {
        postcard::from_bytes(bytes).context("decoding a benchmark episode's detail")
    }
}

/// The batch of a benchmark evaluation: `opts.batch` episodes per task, in the order of
/// [`EvaluationOptions::episodes`].
pub fn batch(run_id: &str, params: &[f32], opts: &EvaluationOptions) -> BatchConfig {
    let mut seeds = Vec::new();
    for &t in &opts.tasks {
        for &c in &opts.conditions {
            let n = benchmark::episodes(t, c).len();
            seeds.extend((0..n).map(|i| episode_seed(t, c, i)));
        }
    }
    let parameters: Vec<f64> = params.iter().map(|&v| v as f64).collect();
    BatchConfig {
        run_id: run_id.to_string(),
        objective: benchmark_objective(opts.governor_kmh),
        tasks: seeds
            .chunks(opts.batch.max(1))
            .map(|chunk| BatchTask {
                parameters: parameters.clone(),
                episode_seeds: chunk.to_vec(),
            })
            .collect(),
    }
}

/// Serves the benchmark as a batch on `service` (which must name the bundle the workers are to
/// drive with), starts `local_workers` in-process driving workers beside any that connect from
/// elsewhere, and builds the tables from the episodes they return.
pub async fn evaluate_over_workers(
    bundle: &Arc<Bundle>,
    params: &[f32],
    opts: &EvaluationOptions,
    service: ServiceConfig,
    local_workers: usize,
    mut progress: impl FnMut(usize, usize),
) -> Result<Evaluation> {
    let bundle_dir = service
        .bundle
        .clone()
        .context("a distributed evaluation serves its bundle to the workers: name it")?;
    let sha = coordinator::service::bundle::hash_path(&bundle_dir)?;
    let run_id = format!("evaluate-{}", &bundle.hash()[..12.min(bundle.hash().len())]);
    let batch = batch(&run_id, params, opts);
    let tasks = batch.tasks.len();
    let all = opts.episodes();
    let mut connect = ConnectOptions::new("");
    connect.token = service.token.clone();
    // As `coordinator serve --local-workers` does: the workers in this process trust the
    // served certificate itself (right for a self-signed one).
    connect.tls = service.tls.as_ref().map(|t| ClientTls {
        ca_pem: t.cert_pem.clone(),
        domain: None,
    });
    let coord = Coordinator::start_batch(batch, service).await?;
    connect.url = coord.url();
    tracing::info!(url = %coord.url(), tasks, episodes = all.len(), "serving the benchmark to workers");
    let workers = spawn_local_workers(&connect, &sha, bundle, local_workers);
    let mut workers: Vec<_> = workers.into_iter().map(Some).collect();
    let mut shown = 0;
    loop {
        tokio::select! {
            _ = coord.finished() => break,
            _ = tokio::time::sleep(Duration::from_secs(2)) => {
                let done = coord.status().evaluations as usize;
                if done != shown {
                    shown = done;
                    progress((done * opts.batch.max(1)).min(all.len()), all.len());
                }
                // A local worker that stopped before the batch ended stopped on an error (a
                // refusal, a failing evaluator): say so instead of waiting for others.
                for slot in &mut workers {
                    if slot.as_ref().is_some_and(|h| h.is_finished())
                        && let Some(h) = slot.take()
                        && let Err(e) = h.await.context("local worker")?
                    {
                        let _ = coord.shutdown("a local worker failed").await;
                        return Err(e.context("a local evaluation worker stopped"));
                    }
                }
            }
        }
    }
    let results = coord.wait_batch().await;
    for w in workers.into_iter().flatten() {
        w.abort();
    }
    let mut driven = Vec::with_capacity(all.len());
    for (episode, stats) in all.iter().zip(results?.into_iter().flatten()) {
        let d = EpisodeDetail::from_bytes(&stats.detail)
            .with_context(|| format!("episode seed {:#x}", stats.seed))?;
        ensure!(
            d.summary.spec == episode.spec,
            "a worker drove another episode than seed {:#x} names",
            stats.seed
        );
        driven.push((d.summary, d.trajectory));
    }
    ensure!(
        driven.len() == all.len(),
        "{} of {} episodes came back",
        driven.len(),
        all.len()
    );
    progress(all.len(), all.len());
    Ok(Evaluation::from_driven(opts, &all, driven))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_benchmark_episode_has_a_seed_that_names_it_and_no_other() {
        for &t in &Task::ALL {
            for &c in &Condition::ALL {
                for (i, e) in benchmark::episodes(t, c).into_iter().enumerate() {
                    let back = episode_from_seed(episode_seed(t, c, i)).unwrap();
                    assert_eq!((back.task, back.condition, back.spec), (t, c, e.spec));
                    assert_eq!((back.seed, back.weather), (e.seed, e.weather));
                }
            }
        }
        let n = benchmark::episodes(Task::Straight, Condition::NewTown).len();
        let e = episode_from_seed(episode_seed(Task::Straight, Condition::NewTown, n)).unwrap_err();
        assert!(e.to_string().contains("which has"), "{e}");
        assert!(episode_from_seed(9 << 32).is_err());
    }

    #[test]
    fn a_benchmark_objective_names_its_governor_and_nothing_else() {
        assert_eq!(benchmark_objective(None), BENCHMARK_OBJECTIVE);
        let governed = benchmark_objective(Some(30.0));
        assert_eq!(governed, "benchmark:corl2017,governor=30");
        assert_eq!(
            read_benchmark_objective(&governed).unwrap().unwrap(),
            Some(30.0)
        );
        assert_eq!(
            read_benchmark_objective(BENCHMARK_OBJECTIVE)
                .unwrap()
                .unwrap(),
            None
        );
        assert!(read_benchmark_objective("driving:town=Town01").is_none());
        for bad in [
            "benchmark:corl2017,governor=-1",
            "benchmark:corl2017,speed=3",
        ] {
            let e = read_benchmark_objective(bad).unwrap().unwrap_err();
            assert!(e.to_string().contains("only ',governor=L'"), "{e}");
        }
    }

    #[test]
    fn a_batch_covers_the_episodes_in_table_order_in_chunks() {
        let opts = EvaluationOptions {
            tasks: vec![Task::Straight],
            conditions: vec![Condition::NewWeather, Condition::NewTown],
            batch: 7,
            threads: 1,
            ..EvaluationOptions::default()
        };
        let b = batch("r", &[0.5, -1.0], &opts);
        let seeds: Vec<u64> = b
            .tasks
            .iter()
            .flat_map(|t| t.episode_seeds.clone())
            .collect();
        let names: Vec<_> = seeds
            .iter()
            .map(|&s| episode_from_seed(s).unwrap().spec)
            .collect();
        let want: Vec<_> = opts.episodes().iter().map(|e| e.spec).collect();
        assert_eq!(names, want);
        assert!(b.tasks.iter().all(|t| t.episode_seeds.len() <= 7));
        assert_eq!(b.tasks[0].parameters, vec![0.5, -1.0]);
        b.validate().unwrap();
    }
}
