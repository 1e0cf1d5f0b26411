//! Choosing the evolved controller: the search distribution's mean moves with the noise of
//! each generation's few episodes, so the final mean is not always the best one the run
//! passed through. The run records its mean every few generations; each recorded mean is
//! driven on the same validation episodes (the training town, weathers and poses, on seeds no
//! generation uses, uncapped as the benchmark drives), and the one with the highest mean return
//! is kept. Nothing from the test town or the test weathers is used.

use crate::fitness::{DrivingConfig, EpisodePlan};
use crate::rollout;
use anyhow::{Result, ensure};
use model::Bundle;
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;

/// The ChaCha stream of the validation seeds; generations use streams 0, 1, 2, ...
const VALIDATION_STREAM: u64 = u64::MAX;

/// The validation episodes of a run whose episodes are seeded from `seed`.
pub fn validation_episodes(cfg: &DrivingConfig, seed: u64, count: usize) -> Vec<EpisodePlan> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(VALIDATION_STREAM);
    (0..count).map(|_| cfg.episode(rng.next_u64())).collect()
}

/// Mean return of each candidate over `plans`, driven without the training cap on `threads`
/// threads (whole candidates per thread, so the result does not depend on the count).
pub fn validation_returns(
    bundle: &Arc<Bundle>,
    cfg: &DrivingConfig,
    plans: &[EpisodePlan],
    candidates: &[Vec<f64>],
    threads: usize,
) -> Result<Vec<f64>> {
    ensure!(!plans.is_empty(), "no validation episodes");
    let per_thread = candidates.len().div_ceil(threads.max(1)).max(1);
    let chunks: Vec<&[Vec<f64>]> = candidates.chunks(per_thread).collect();
    let results: Vec<Result<Vec<f64>>> = std::thread::scope(|s| {
        let handles: Vec<_> = chunks
            .iter()
            .map(|chunk| s.spawn(move || chunk_returns(bundle, cfg, plans, chunk)))
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a validation thread panicked")))
            })
            .collect()
    });
    let mut out = Vec::with_capacity(candidates.len());
    for r in results {
        out.extend(r?);
    }
    Ok(out)
}

/// All episodes of all candidates of a chunk in one lockstep batch.
fn chunk_returns(
    bundle: &Arc<Bundle>,
    cfg: &DrivingConfig,
    plans: &[EpisodePlan],
    candidates: &[Vec<f64>],
) -> Result<Vec<f64>> {
    let params: Vec<Vec<f32>> = candidates
        .iter()
        .map(|c| c.iter().map(|&v| v as f32).collect())
        .collect();
    let mut per_episode: Vec<&[f32]> = Vec::new();
    let mut all_plans = Vec::new();
    for p in &params {
        for plan in plans {
            per_episode.push(p);
            all_plans.push(*plan);
        }
    }
    let driven = rollout::drive(bundle, &per_episode, &all_plans, cfg.reward, None, &[])?;
    Ok(driven
        .chunks(plans.len())
        .map(|d| d.iter().map(|e| e.summary.return_ as f64).sum::<f64>() / plans.len() as f64)
        .collect())
}

/// The index of the highest return; the first one on ties (candidates come in generation
/// order, so an earlier mean wins a tie).
pub fn best_index(returns: &[f64]) -> Option<usize> {
    let mut best: Option<usize> = None;
    for (i, r) in returns.iter().enumerate() {
        if best.is_none_or(|b| *r > returns[b]) {
            best = Some(i);
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_seeds_are_fixed_and_not_a_generations() {
        let cfg = DrivingConfig::default();
        let a = validation_episodes(&cfg, 1, 5);
        assert_eq!(a, validation_episodes(&cfg, 1, 5));
        assert_ne!(a, validation_episodes(&cfg, 2, 5));
        let training = coordinator::service::generation::episode_seeds(1, 0, 5);
        assert!(a.iter().all(|p| !training.contains(&p.seed)));
    }

    #[test]
    fn the_first_best_return_wins() {
        assert_eq!(best_index(&[1.0, 3.0, 2.0, 3.0]), Some(1));
        assert_eq!(best_index(&[]), None);
    }
}
