//! Training M on pre-encoded latents (paper Algorithm 1, step 3): windows of consecutive steps
//! inside episodes, AdamW, a held-out split, and the naive predictor "z_{t+1} = z_t" as the
//! baseline M has to beat (same KL metric, paper eq. 6).

use std::path::Path;

use crate::optim::AdamW;
use anyhow::{Result, ensure};
use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::MemoryConfig;
use crate::dataset::{Dataset, KIND_LATENTS, split_shards};
use crate::memory::{Memory, Window, naive_loss};
use crate::train_vae::{OPTIMIZER_STATE, TRAIN_STATE, TrainState};

/// The latents of one episode (row-major `[len, latent]`) and its actions (`[len, 2]`).
pub struct EpisodeLatents {
    pub mu: Vec<f32>,
    pub logvar: Vec<f32>,
    pub actions: Vec<f32>,
}

impl EpisodeLatents {
    pub fn len(&self) -> usize {
        self.actions.len() / 2
    }
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }
}

/// Episodes of latents, split wherever the episode id changes. Latents are small (1 KB a frame
/// at paper sizes, 180 MB for 5 hours), so M's training set is held in memory.
pub fn load_episodes(data: &Dataset, shards: &[usize]) -> Result<Vec<EpisodeLatents>> {
    ensure!(
        data.manifest.kind == KIND_LATENTS,
        "{} holds {} data, not latents (run `model encode` first)",
        data.dir.display(),
        data.manifest.kind
    );
    let mut out: Vec<EpisodeLatents> = Vec::new();
    let mut last: Option<u32> = None;
    for &i in shards {
        let s = data.read_shard(i)?;
        let (mu, lv, act, ep) = (
            s.f32("mu")?,
            s.f32("logvar")?,
            s.f32("actions")?,
            s.u32("episode")?,
        );
        let l = s.row_len("mu")?;
        for r in 0..s.rows {
            if last != Some(ep[r]) {
                out.push(EpisodeLatents {
                    mu: Vec::new(),
                    logvar: Vec::new(),
                    actions: Vec::new(),
                });
                last = Some(ep[r]);
            }
            let e = out.last_mut().expect("pushed above");
            e.mu.extend_from_slice(&mu[r * l..(r + 1) * l]);
            e.logvar.extend_from_slice(&lv[r * l..(r + 1) * l]);
            e.actions.extend_from_slice(&act[r * 2..(r + 1) * 2]);
        }
    }
    Ok(out)
}

/// Start positions of non-overlapping windows of `seq` steps (plus the target step), with a
/// random offset per episode when `rng` is given.
pub fn window_starts(
    episodes: &[EpisodeLatents],
    seq: usize,
    rng: Option<&mut ChaCha8Rng>,
) -> Vec<(usize, usize)> {
    let mut rng = rng;
    let mut out = Vec::new();
    for (e, ep) in episodes.iter().enumerate() {
        if ep.len() < seq + 1 {
            continue;
        }
        let slack = (ep.len() - 1) % seq;
        let offset = match rng.as_deref_mut() {
            Some(r) => rand::Rng::random_range(r, 0..=slack),
            None => 0,
        };
        let mut s = offset;
        while s + seq < ep.len() {
            out.push((e, s));
            s += seq;
        }
    }
    out
}

/// Tensors for a batch of windows.
pub fn make_window(
    episodes: &[EpisodeLatents],
    picks: &[(usize, usize)],
    seq: usize,
    latent: usize,
) -> Result<Window> {
    let n = picks.len();
    let mut z = Vec::with_capacity(n * seq * latent);
    let mut lv = Vec::with_capacity(n * seq * latent);
    let mut nz = Vec::with_capacity(n * seq * latent);
    let mut nlv = Vec::with_capacity(n * seq * latent);
    let mut a = Vec::with_capacity(n * seq * 2);
    for &(e, s) in picks {
        let ep = &episodes[e];
        z.extend_from_slice(&ep.mu[s * latent..(s + seq) * latent]);
        lv.extend_from_slice(&ep.logvar[s * latent..(s + seq) * latent]);
        nz.extend_from_slice(&ep.mu[(s + 1) * latent..(s + 1 + seq) * latent]);
        nlv.extend_from_slice(&ep.logvar[(s + 1) * latent..(s + 1 + seq) * latent]);
        a.extend_from_slice(&ep.actions[s * 2..(s + seq) * 2]);
    }
    let t = |v: Vec<f32>, d: usize| Tensor::from_vec(v, (n, seq, d), &Device::Cpu);
    Ok(Window {
        z: t(z, latent)?,
        logvar: t(lv, latent)?,
        action: t(a, 2)?,
        next_mu: t(nz, latent)?,
        next_logvar: t(nlv, latent)?,
    })
}

#[derive(Clone, Debug)]
pub struct MemoryTrainOptions {
    pub epochs: usize,
    pub batch: usize,
    /// Steps per training window (truncated backpropagation through time).
    pub seq: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub seed: u64,
    pub val_fraction: f64,
}

impl Default for MemoryTrainOptions {
    fn default() -> Self {
        Self {
            epochs: 20,
            batch: 32,
            seq: 32,
            lr: 1e-3,
            weight_decay: 0.0,
            seed: 0,
            val_fraction: 0.1,
        }
    }
}

pub struct MemoryTrainer {
    pub memory: Memory,
    pub opt: AdamW,
}

impl MemoryTrainer {
    pub fn new(memory: Memory, lr: f64, weight_decay: f64) -> Result<Self> {
        let opt = AdamW::new(&memory.params, lr, weight_decay);
        Ok(Self { memory, opt })
    }

    pub fn step(&mut self, w: &Window) -> Result<f32> {
        let loss = self.memory.loss(w)?;
        self.opt.backward_step(&loss)?;
        Ok(loss.to_scalar::<f32>()?)
    }
}

/// Mean KL of M and of the naive predictor over every window of the episodes.
pub fn evaluate_memory(
    memory: &Memory,
    episodes: &[EpisodeLatents],
    seq: usize,
    batch: usize,
) -> Result<(f32, f32)> {
    let starts = window_starts(episodes, seq, None);
    ensure!(
        !starts.is_empty(),
        "no episode is longer than {seq} steps: nothing to evaluate (use a smaller --seq)"
    );
    let (mut m, mut naive) = (0.0f64, 0.0f64);
    for chunk in starts.chunks(batch.max(1)) {
        let w = make_window(episodes, chunk, seq, memory.config.latent)?;
        let weight = chunk.len() as f64 / starts.len() as f64;
        m += memory.loss(&w)?.to_scalar::<f32>()? as f64 * weight;
        naive += naive_loss(&w)?.to_scalar::<f32>()? as f64 * weight;
    }
    Ok((m as f32, naive as f32))
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MemoryEpoch {
    pub epoch: usize,
    pub train_kl: f32,
    pub val_kl: f32,
    /// The naive predictor's KL on the same held-out windows.
    pub val_naive_kl: f32,
    pub windows_per_s: f32,
    /// Training windows this epoch, and the optimiser steps they made (one per batch): what
    /// M's training amounts to scales with the data, not with the epochs alone.
    #[serde(default)]
    pub windows: usize,
    #[serde(default)]
    pub steps: usize,
}

/// Trains M and writes `memory.json`, `memory.safetensors` and `train_state.json` into `out`
/// after every epoch, with AdamW's state in `optimizer.safetensors`; `resume` continues from
/// there (weights, optimiser moments, epoch count).
pub fn train_memory(
    data: &Dataset,
    out: &Path,
    config: &MemoryConfig,
    opts: &MemoryTrainOptions,
    resume: bool,
) -> Result<Vec<MemoryEpoch>> {
    ensure!(
        opts.seq > 0,
        "the training window (--seq) must be at least 1 step"
    );
    let (train, val) = split_shards(data.shards(), opts.val_fraction)?;
    let train_eps = load_episodes(data, &train)?;
    let val_eps = load_episodes(data, &val)?;
    if let Some(spec) = data.array("mu") {
        ensure!(
            spec.row_shape == [config.latent],
            "{} holds latents of size {:?}, the memory takes {}",
            data.dir.display(),
            spec.row_shape,
            config.latent
        );
    }
    let state_path = out.join(TRAIN_STATE);
    let (memory, mut state) = if resume && state_path.exists() {
        let m = Memory::load(out)?;
        ensure!(
            &m.config == config,
            "checkpoint in {} has config {:?}, not {config:?}",
            out.display(),
            m.config
        );
        (
            m,
            support::read_json::<TrainState<MemoryEpoch>>(&state_path)?,
        )
    } else {
        (
            Memory::new(config, opts.seed)?,
            TrainState {
                epochs_done: 0,
                history: Vec::new(),
            },
        )
    };
    let mut trainer = MemoryTrainer::new(memory, opts.lr, opts.weight_decay)?;
    if state.epochs_done > 0 {
        trainer.opt.load(&out.join(OPTIMIZER_STATE))?;
    }
    for epoch in state.epochs_done..opts.epochs {
        let mut rng = ChaCha8Rng::seed_from_u64(opts.seed.wrapping_add(1 + epoch as u64));
        let mut starts = window_starts(&train_eps, opts.seq, Some(&mut rng));
        ensure!(
            !starts.is_empty(),
            "no training episode is longer than {} steps (use a smaller --seq)",
            opts.seq
        );
        starts.shuffle(&mut rng);
        let pb = crate::progress::bar(
            starts.len() as u64,
            &format!("M epoch {}/{}", epoch + 1, opts.epochs),
            "windows",
        );
        let t0 = std::time::Instant::now();
        let (mut sum, mut n) = (0.0f64, 0usize);
        for chunk in starts.chunks(opts.batch.max(1)) {
            let w = make_window(&train_eps, chunk, opts.seq, config.latent)?;
            let l = trainer.step(&w)?;
            sum += l as f64;
            n += 1;
            pb.inc(chunk.len() as u64);
            pb.set_message(format!("KL {l:.3}"));
        }
        pb.finish_and_clear();
        let (val_kl, val_naive_kl) =
            evaluate_memory(&trainer.memory, &val_eps, opts.seq, opts.batch)?;
        let record = MemoryEpoch {
            epoch: epoch + 1,
            train_kl: (sum / n.max(1) as f64) as f32,
            val_kl,
            val_naive_kl,
            windows_per_s: starts.len() as f32 / t0.elapsed().as_secs_f32().max(1e-9),
            windows: starts.len(),
            steps: n,
        };
        tracing::info!(
            "M epoch {}: train KL {:.4}, held-out KL {:.4} (naive z_t+1 = z_t: {:.4}), {} windows in {} steps, {:.1} windows/s",
            record.epoch,
            record.train_kl,
            record.val_kl,
            record.val_naive_kl,
            record.windows,
            record.steps,
            record.windows_per_s
        );
        state.history.push(record);
        state.epochs_done = epoch + 1;
        trainer.memory.save(out)?;
        trainer.opt.save(&out.join(OPTIMIZER_STATE))?;
        support::write_json(&state_path, &state)?;
    }
    Ok(state.history)
}
