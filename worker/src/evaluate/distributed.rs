//! The benchmark spread over workers: the episodes become a coordinator batch (one task per
//! chunk of episodes, every task with the same controller, or none where the modular pipeline
//! drives and the objective names its rules), any driving worker that connects
//! drives them, and the tables are built from the episodes that come back exactly as from
//! episodes driven here.
//!
//! A task's episode seeds name benchmark episodes ([`episode_seed`]); each result carries the
//! episode's whole summary and path in `EpisodeStats.detail` ([`EpisodeDetail`]), so the report,
//! pictures included, is the one a local evaluation writes.

use super::{Evaluation, EvaluationOptions};
use crate::driving::agent::Agent;
use crate::driving::objective::{BenchmarkDrive, EpisodeDetail, episode_seed};
use crate::driving::worker::spawn_local_workers;
use anyhow::{Context, Result, bail, ensure};
use coordinator::client::{ClientTls, ConnectOptions};
use coordinator::service::{BatchConfig, BatchTask};
use coordinator::{Coordinator, ServiceConfig};
use sim::benchmark;

use std::time::Duration;

/// The batch of `agent`'s benchmark evaluation: `opts.batch` episodes per task, in the order of
/// [`EvaluationOptions::episodes`].
pub fn batch(run_id: &str, agent: &Agent, opts: &EvaluationOptions) -> Result<BatchConfig> {
    let (parameters, modular) = match agent {
        Agent::Controller { params, .. } => (params.iter().map(|&v| v as f64).collect(), None),
        Agent::Modular(settings) => (Vec::new(), Some(*settings)),
        Agent::ModularOnV { .. } => {
            bail!("the modular pipeline on V's drawing is evaluated here only, not over workers")
        }
    };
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
    Ok(BatchConfig {
        run_id: run_id.to_string(),
        objective: BenchmarkDrive {
            governor_kmh: opts.governor_kmh,
            modular,
        }
        .objective(),
        tasks,
    })
}

/// Serves `agent`'s benchmark as a batch on `service` (which must name the bundle the workers
/// are to drive a controller with; the modular pipeline needs none), starts `local_workers`
/// in-process driving workers beside any that connect from elsewhere, and builds the tables
/// from the episodes they return.
pub async fn evaluate_over_workers(
    agent: &Agent,
    opts: &EvaluationOptions,
    service: ServiceConfig,
    local_workers: usize,
    mut progress: impl FnMut(usize, usize),
) -> Result<Evaluation> {
    let (bundle, sha, run_id) = match agent {
        Agent::Controller { bundle, .. } => {
            let dir = service.bundle.clone().context(
                "a controller's distributed evaluation serves its bundle to the workers: name it",
            )?;
            let hash = bundle.hash();
            let run_id = format!("evaluate-{}", &hash[..12.min(hash.len())]);
            (
                Some(bundle),
                coordinator::service::bundle::hash_path(&dir)?,
                run_id,
            )
        }
        Agent::ModularOnV { .. } => {
            bail!("the modular pipeline on V's drawing is evaluated here only, not over workers")
        }
        Agent::Modular(_) => {
            ensure!(
                service.bundle.is_none(),
                "the modular pipeline's distributed evaluation serves no bundle"
            );
            (None, String::new(), "evaluate-mp".to_string())
        }
    };
    let batch = batch(&run_id, agent, opts)?;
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
    Ok(Evaluation::driven_by(agent, opts, &all, driven))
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
        let b = batch("r", &Agent::Modular(Default::default()), &opts).unwrap();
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
        // The modular pipeline's tasks carry no parameters: the objective names its rules.
        assert!(b.tasks.iter().all(|t| t.parameters.is_empty()));
        assert!(b.objective.contains("\"modular\""), "{}", b.objective);
        b.validate().unwrap();
    }
}
