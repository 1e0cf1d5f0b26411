//! The benchmark spread over workers: the episodes become a coordinator batch (one task per
//! chunk of episodes, every task with the same controller), any driving worker that connects
//! drives them, and the tables are built from the episodes that come back exactly as from
//! episodes driven here.
//!
//! A task's episode seeds name benchmark episodes ([`episode_seed`]); each result carries the
//! episode's whole summary and path in `EpisodeStats.detail` ([`EpisodeDetail`]), so the report,
//! pictures included, is the one a local evaluation writes.

use super::{Evaluation, EvaluationOptions};
use crate::driving::objective::{BenchmarkDrive, EpisodeDetail, episode_seed};
use crate::driving::worker::spawn_local_workers;
use anyhow::{Context, Result, ensure};
use coordinator::client::{ClientTls, ConnectOptions};
use coordinator::service::{BatchConfig, BatchTask};
use coordinator::{Coordinator, ServiceConfig};
use model::Bundle;
use sim::benchmark;
use std::sync::Arc;
use std::time::Duration;

/// The batch of a benchmark evaluation: `opts.batch` episodes per task, in the order of
/// [`EvaluationOptions::episodes`].
pub fn batch(run_id: &str, params: &[f32], opts: &EvaluationOptions) -> BatchConfig {
    let parameters: Vec<f64> = params.iter().map(|&v| v as f64).collect();
    let mut tasks = Vec::new();
    for &t in &opts.tasks {
        for &c in &opts.conditions {
            // Chunks stay within one task and condition, so the page can count each.
            let n = benchmark::episodes(t, c).len();
            let seeds: Vec<u64> = (0..n).map(|i| episode_seed(t, c, i)).collect();
            tasks.extend(seeds.chunks(opts.batch.max(1)).map(|chunk| BatchTask {
                parameters: parameters.clone(),
                episode_seeds: chunk.to_vec(),
                label: format!("{} / {}", t.name(), c.name()),
            }));
        }
    }
    BatchConfig {
        run_id: run_id.to_string(),
        objective: BenchmarkDrive {
            governor_kmh: opts.governor_kmh,
        }
        .objective(),
        tasks,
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
                let done = coord.dashboard().batch.map_or(0, |b| b.episodes_done);
                if done != shown {
                    shown = done;
                    progress(done, all.len());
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
    use crate::driving::objective::episode_from_seed;
    use sim::benchmark::{Condition, Task};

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
