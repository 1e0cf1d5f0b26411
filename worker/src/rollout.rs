//! Rollouts: frozen V + M with one controller per episode, driving several episodes of the
//! simulator in lockstep so that each step makes one batched V call for all of them.

use crate::fitness::EpisodePlan;
use anyhow::{Context, Result};
use model::{BatchedPolicy, Bundle};
use sim::{CameraConfig, Env, EnvConfig, EpisodeSummary, Frame, RewardConfig};
use std::sync::Arc;

/// An episode as driven: the benchmark's summary, and the frames of those asked to be recorded.
#[derive(Clone, Debug)]
pub struct Driven {
    pub plan: EpisodePlan,
    pub summary: EpisodeSummary,
    pub trajectory: Vec<sim::geom::Vec2>,
    pub frames: Vec<Frame>,
}

/// Drives `plans[i]` with controller `params[i]`, all in lockstep. `record` lists the episodes
/// whose frames are kept (for GIFs); `max_steps` caps every episode.
pub fn drive(
    bundle: &Arc<Bundle>,
    params: &[&[f32]],
    plans: &[EpisodePlan],
    reward: RewardConfig,
    max_steps: Option<u32>,
    record: &[usize],
) -> Result<Vec<Driven>> {
    anyhow::ensure!(
        params.len() == plans.len(),
        "{} controllers for {} episodes",
        params.len(),
        plans.len()
    );
    let side = bundle.image_size();
    let mut policy = BatchedPolicy::new(bundle.clone(), params)?;
    let mut envs = Vec::with_capacity(plans.len());
    for p in plans {
        let cfg = EnvConfig {
            town: p.town,
            weather: p.weather,
            camera: Some(CameraConfig::sized(side, side)),
            reward,
            ..EnvConfig::default()
        };
        let mut env = Env::new(cfg)?;
        env.reset(p.spec, p.seed)
            .with_context(|| format!("starting episode {p:?}"))?;
        envs.push(env);
    }
    let mut frames: Vec<Vec<Frame>> = vec![Vec::new(); plans.len()];
    for &i in record {
        frames[i].push(envs[i].frame().clone());
    }
    let running = |env: &Env| {
        !env.done() && max_steps.is_none_or(|m| env.measurements().is_some_and(|x| x.step < m))
    };
    loop {
        let live: Vec<Option<&Frame>> =
            envs.iter().map(|e| running(e).then(|| e.frame())).collect();
        if live.iter().all(Option::is_none) {
            break;
        }
        let actions = policy.step_frames(&live)?;
        for (i, a) in actions.into_iter().enumerate() {
            if let Some(a) = a {
                envs[i]
                    .step(a.into())
                    .with_context(|| format!("episode {i} (seed {})", plans[i].seed))?;
                if record.contains(&i) {
                    frames[i].push(envs[i].frame().clone());
                }
            }
        }
    }
    Ok(envs
        .iter()
        .zip(plans)
        .zip(frames)
        .map(|((env, &plan), frames)| Driven {
            plan,
            summary: env.summary().expect("every episode was reset"),
            trajectory: env.trajectory().to_vec(),
            frames,
        })
        .collect())
}
