//! Training V on a frame data set (paper Algorithm 1, step 2): AdamW on mini-batches shuffled
//! across shards, a held-out split, a per-epoch checkpoint and resume.

use std::path::Path;

use crate::optim::AdamW;
use anyhow::{Context, Result, ensure};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::VaeConfig;
use crate::dataset::{Dataset, KIND_FRAMES, split_shards};
use crate::vae::{Vae, VaeLoss, frames_to_tensor, inputs_to_tensor};

/// What V's decoder learns to draw from z.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VaeTarget {
    /// The frame itself: the paper's VAE.
    #[default]
    Frame,
    /// The frame's semantic segmentation (road, lane marking, sidewalk, ...), in the
    /// simulator's class colours: the encoder still sees only the camera frame, but z must
    /// keep where the road, its markings and its edges are, and may forget their colours.
    Segmentation,
    /// The segmentation with buildings, sky and everything else off the road and pavement drawn
    /// as one background: z need keep nothing of the skyline, which differs most between towns.
    Road,
}

impl VaeTarget {
    /// The colour V is to draw for a pixel of segmentation class `class`.
    pub fn class_colour(self, class: u8) -> [u8; 3] {
        use sim::SegClass;
        let class = SegClass::ALL[(class as usize).min(7)];
        match (self, class) {
            (VaeTarget::Road, SegClass::Building | SegClass::Sky) => SegClass::Other.palette(),
            _ => class.palette(),
        }
    }
}

impl std::str::FromStr for VaeTarget {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "frame" => Ok(VaeTarget::Frame),
            "segmentation" => Ok(VaeTarget::Segmentation),
            "road" => Ok(VaeTarget::Road),
            _ => anyhow::bail!("unknown V target '{s}': expected frame, segmentation or road"),
        }
    }
}

#[derive(Clone, Debug)]
pub struct VaeTrainOptions {
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    /// Free bits per latent dimension (World Models: 0.5); 0 disables it.
    pub kl_tolerance: f32,
    pub seed: u64,
    pub val_fraction: f64,
    /// Shards held in memory at once; frames are shuffled across all of them.
    pub shuffle_shards: usize,
    /// Colour jitter J: each training frame's red, green and blue are scaled by gains drawn
    /// from [1 - J, 1 + J], one per channel and frame, so that V learns lines, kerbs and the
    /// road whatever their tint and brightness (white lines can come out yellow, grey kerbs
    /// red, asphalt lighter). 0 trains on the frames as recorded; held-out losses are always
    /// on the frames as recorded.
    pub colour_jitter: f32,
    /// What the decoder is scored against (the frame, or its segmentation).
    pub target: VaeTarget,
}

impl Default for VaeTrainOptions {
    fn default() -> Self {
        Self {
            epochs: 10,
            batch: 32,
            lr: 1e-3,
            weight_decay: 0.0,
            kl_tolerance: 0.5,
            seed: 0,
            val_fraction: 0.1,
            shuffle_shards: 4,
            colour_jitter: 0.0,
            target: VaeTarget::Frame,
        }
    }
}

/// A VAE with its optimiser: one call per mini-batch.
pub struct VaeTrainer {
    pub vae: Vae,
    pub opt: AdamW,
    kl_tolerance: f32,
}

impl VaeTrainer {
    pub fn new(vae: Vae, lr: f64, weight_decay: f64, kl_tolerance: f32) -> Result<Self> {
        let opt = AdamW::new(&vae.params, lr, weight_decay);
        Ok(Self {
            vae,
            opt,
            kl_tolerance,
        })
    }

    /// One AdamW step on a batch of frames; returns the loss before the step.
    pub fn step(&mut self, frames: &[&[u8]], rng: &mut ChaCha8Rng) -> Result<VaeLoss> {
        self.step_to(frames, frames, rng)
    }

    /// [`VaeTrainer::step`] with the decoder scored against `targets` (one per frame, same size).
    pub fn step_to(
        &mut self,
        frames: &[&[u8]],
        targets: &[&[u8]],
        rng: &mut ChaCha8Rng,
    ) -> Result<VaeLoss> {
        let size = self.vae.config.image_size;
        let x = inputs_to_tensor(frames, &self.vae.config)?;
        let y = frames_to_tensor(targets, size)?;
        let (loss, report) = self.vae.loss_to(&x, &y, self.kl_tolerance, Some(rng))?;
        self.opt.backward_step(&loss)?;
        Ok(report)
    }

    /// The loss with z = mu (no sampling), averaged over frames, in batches.
    pub fn evaluate(&self, frames: &[&[u8]], batch: usize) -> Result<VaeLoss> {
        evaluate(&self.vae, frames, frames, batch, self.kl_tolerance)
    }
}

/// The loss with z = mu of `frames` against `targets` (the frames themselves for the paper's V).
pub fn evaluate(
    vae: &Vae,
    frames: &[&[u8]],
    targets: &[&[u8]],
    batch: usize,
    kl_tolerance: f32,
) -> Result<VaeLoss> {
    let mut sum = VaeLoss {
        reconstruction: 0.0,
        kl: 0.0,
        total: 0.0,
    };
    let size = vae.config.image_size;
    for (chunk, target) in frames
        .chunks(batch.max(1))
        .zip(targets.chunks(batch.max(1)))
    {
        let x = inputs_to_tensor(chunk, &vae.config)?;
        let y = frames_to_tensor(target, size)?;
        let (_, l) = vae.loss_to(&x, &y, kl_tolerance, None)?;
        let w = chunk.len() as f32 / frames.len() as f32;
        sum.reconstruction += l.reconstruction * w;
        sum.kl += l.kl * w;
        sum.total += l.total * w;
    }
    Ok(sum)
}

/// The held-out loss over some shards, read one at a time (the held-out part of a large data set
/// need not fit in memory either).
pub fn evaluate_shards(
    vae: &Vae,
    data: &Dataset,
    shards: &[usize],
    target: VaeTarget,
    batch: usize,
    kl_tolerance: f32,
) -> Result<VaeLoss> {
    let total: usize = shards.iter().map(|&i| data.manifest.shards[i].rows).sum();
    let mut sum = VaeLoss {
        reconstruction: 0.0,
        kl: 0.0,
        total: 0.0,
    };
    for &i in shards {
        let (buffers, targets) = load_frames(data, &[i], target)?;
        let fb = vae.config.frame_bytes();
        let frames = frames_of(&buffers, fb);
        let targets = targets
            .as_deref()
            .map_or_else(|| frames.clone(), |t| frames_of(t, fb));
        let l = evaluate(vae, &frames, &targets, batch, kl_tolerance)?;
        let w = frames.len() as f32 / total.max(1) as f32;
        sum.reconstruction += l.reconstruction * w;
        sum.kl += l.kl * w;
        sum.total += l.total * w;
    }
    Ok(sum)
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct VaeEpoch {
    pub epoch: usize,
    pub train_loss: f32,
    pub val_loss: f32,
    pub val_reconstruction: f32,
    pub val_kl: f32,
    pub frames_per_s: f32,
}

/// What a checkpoint directory records besides the weights.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainState<E> {
    pub epochs_done: usize,
    pub history: Vec<E>,
}

pub const TRAIN_STATE: &str = "train_state.json";
pub const OPTIMIZER_STATE: &str = "optimizer.safetensors";

/// The frame buffers of some shards, to draw frames from, and with the segmentation target
/// the buffers of what V is to draw for them (the segmentation in class colours).
type Buffers = (Vec<Vec<u8>>, Option<Vec<Vec<u8>>>);

fn load_frames(data: &Dataset, shards: &[usize], target: VaeTarget) -> Result<Buffers> {
    let mut frames = Vec::with_capacity(shards.len());
    let mut targets = Vec::new();
    for &i in shards {
        let shard = data.read_shard(i)?;
        frames.push(shard.u8("frames")?.to_vec());
        if target != VaeTarget::Frame {
            targets.push(segmentation_colours(shard.u8("segmentation")?, target));
        }
    }
    Ok((frames, (target != VaeTarget::Frame).then_some(targets)))
}

/// Class ids to the colours V is to draw, 3 bytes a pixel.
fn segmentation_colours(classes: &[u8], target: VaeTarget) -> Vec<u8> {
    classes
        .iter()
        .flat_map(|&c| target.class_colour(c))
        .collect()
}

fn frames_of(buffers: &[Vec<u8>], frame_bytes: usize) -> Vec<&[u8]> {
    buffers
        .iter()
        .flat_map(|b| b.chunks_exact(frame_bytes))
        .collect()
}

/// Checks that a data set holds frames of this VAE's size.
/// Checks that `data` holds segmentations of V's frame size (the segmentation targets need them).
pub fn check_segmentation(data: &Dataset, config: &VaeConfig) -> Result<()> {
    let s = config.image_size;
    let spec = data.array("segmentation").with_context(|| {
        format!(
            "{} has no `segmentation` array, which V's segmentation targets need (collect it again with this version)",
            data.dir.display()
        )
    })?;
    ensure!(
        spec.row_shape == [s, s],
        "{} holds segmentations of shape {:?}, the VAE takes [{s}, {s}]",
        data.dir.display(),
        spec.row_shape
    );
    Ok(())
}

pub fn check_frames(data: &Dataset, config: &VaeConfig) -> Result<()> {
    ensure!(
        data.manifest.kind == KIND_FRAMES,
        "{} holds {} data, not frames",
        data.dir.display(),
        data.manifest.kind
    );
    let spec = data
        .array("frames")
        .with_context(|| format!("{} has no `frames` array", data.dir.display()))?;
    let s = config.image_size;
    ensure!(
        spec.row_shape == [s, s, 3],
        "{} holds frames of shape {:?}, the VAE takes [{s}, {s}, 3]",
        data.dir.display(),
        spec.row_shape
    );
    Ok(())
}

/// Copies of `frames` (interleaved RGB) with each frame's channels scaled by gains in
/// [1 - amount, 1 + amount], saturating.
fn jitter(frames: &[&[u8]], amount: f32, rng: &mut ChaCha8Rng) -> Vec<Vec<u8>> {
    use rand::Rng;
    frames
        .iter()
        .map(|f| {
            let gain: [f32; 3] =
                std::array::from_fn(|_| 1.0 + amount * rng.random_range(-1.0f32..=1.0));
            f.chunks_exact(3)
                .flat_map(|px| [0, 1, 2].map(|c| (px[c] as f32 * gain[c]).round().min(255.0) as u8))
                .collect()
        })
        .collect()
}

/// Trains V and writes `vae.json`, `vae.safetensors` and `train_state.json` into `out` after
/// every epoch, with AdamW's state in `optimizer.safetensors`. With `resume`, continues from the
/// checkpoint in `out`: weights, optimiser moments and epoch count.
pub fn train_vae(
    data: &Dataset,
    out: &Path,
    config: &VaeConfig,
    opts: &VaeTrainOptions,
    resume: bool,
) -> Result<Vec<VaeEpoch>> {
    check_frames(data, config)?;
    let (train, val) = split_shards(data.shards(), opts.val_fraction)?;
    let state_path = out.join(TRAIN_STATE);
    let (vae, mut state) = if resume && state_path.exists() {
        let vae = Vae::load(out)?;
        ensure!(
            &vae.config == config,
            "checkpoint in {} has config {:?}, not {config:?}",
            out.display(),
            vae.config
        );
        (
            vae,
            support::read_json::<TrainState<VaeEpoch>>(&state_path)?,
        )
    } else {
        (
            Vae::new(config, opts.seed)?,
            TrainState {
                epochs_done: 0,
                history: Vec::new(),
            },
        )
    };
    let mut trainer = VaeTrainer::new(vae, opts.lr, opts.weight_decay, opts.kl_tolerance)?;
    if state.epochs_done > 0 {
        trainer.opt.load(&out.join(OPTIMIZER_STATE))?;
    }
    let fb = config.frame_bytes();
    let train_rows: usize = train.iter().map(|&i| data.manifest.shards[i].rows).sum();
    ensure!(
        (0.0..1.0).contains(&opts.colour_jitter),
        "colour jitter must be in [0, 1), got {}",
        opts.colour_jitter
    );
    if opts.target != VaeTarget::Frame {
        check_segmentation(data, config)?;
    }
    for epoch in state.epochs_done..opts.epochs {
        let mut rng = ChaCha8Rng::seed_from_u64(opts.seed.wrapping_add(1 + epoch as u64));
        // Its own stream, so that turning jitter on leaves the shuffle and z's noise as they were.
        let mut jitter_rng = ChaCha8Rng::seed_from_u64(opts.seed ^ 0x6a17_7e5d);
        jitter_rng.set_stream(epoch as u64);
        let mut order = train.clone();
        order.shuffle(&mut rng);
        let pb = crate::progress::bar(
            train_rows as u64,
            &format!("V epoch {}/{}", epoch + 1, opts.epochs),
            "frames",
        );
        let start = std::time::Instant::now();
        let (mut loss_sum, mut batches) = (0.0f64, 0usize);
        for group in order.chunks(opts.shuffle_shards.max(1)) {
            let (buffers, targets) = load_frames(data, group, opts.target)?;
            let frames = frames_of(&buffers, fb);
            let targets = targets
                .as_deref()
                .map_or_else(|| frames.clone(), |t| frames_of(t, fb));
            // Shuffled as pairs: the same permutation the frames alone would get.
            let mut pairs: Vec<(&[u8], &[u8])> = frames.into_iter().zip(targets).collect();
            pairs.shuffle(&mut rng);
            for batch in pairs.chunks(opts.batch.max(1)) {
                let (inputs, targets): (Vec<&[u8]>, Vec<&[u8]>) = batch.iter().copied().unzip();
                let l = if opts.colour_jitter > 0.0 {
                    let tinted = jitter(&inputs, opts.colour_jitter, &mut jitter_rng);
                    let refs: Vec<&[u8]> = tinted.iter().map(Vec::as_slice).collect();
                    // The target is what the frame shows, whatever its tint.
                    let targets = if opts.target == VaeTarget::Frame {
                        &refs
                    } else {
                        &targets
                    };
                    trainer.step_to(&refs, targets, &mut rng)?
                } else {
                    trainer.step_to(&inputs, &targets, &mut rng)?
                };
                loss_sum += l.total as f64;
                batches += 1;
                pb.inc(batch.len() as u64);
                pb.set_message(format!("loss {:.2}", l.total));
            }
        }
        pb.finish_and_clear();
        let secs = start.elapsed().as_secs_f32();
        let v = evaluate_shards(
            &trainer.vae,
            data,
            &val,
            opts.target,
            opts.batch,
            opts.kl_tolerance,
        )?;
        let record = VaeEpoch {
            epoch: epoch + 1,
            train_loss: (loss_sum / batches.max(1) as f64) as f32,
            val_loss: v.total,
            val_reconstruction: v.reconstruction,
            val_kl: v.kl,
            frames_per_s: train_rows as f32 / secs.max(1e-9),
        };
        tracing::info!(
            "V epoch {}: train loss {:.3}, held-out loss {:.3} (reconstruction {:.3}, KL {:.3}), {:.1} frames/s",
            record.epoch,
            record.train_loss,
            record.val_loss,
            record.val_reconstruction,
            record.val_kl,
            record.frames_per_s
        );
        state.history.push(record);
        state.epochs_done = epoch + 1;
        trainer.vae.save(out)?;
        trainer.opt.save(&out.join(OPTIMIZER_STATE))?;
        support::write_json(&state_path, &state)?;
    }
    Ok(state.history)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_road_target_draws_everything_off_the_street_as_one_background() {
        use sim::SegClass;
        let colours = |target: VaeTarget| -> Vec<[u8; 3]> {
            SegClass::ALL
                .iter()
                .map(|&c| target.class_colour(c as u8))
                .collect()
        };
        let seg = colours(VaeTarget::Segmentation);
        let road = colours(VaeTarget::Road);
        let distinct = |c: &[[u8; 3]]| c.iter().collect::<std::collections::HashSet<_>>().len();
        assert_eq!(distinct(&seg), 8);
        assert_eq!(distinct(&road), 6);
        let background = SegClass::Other.palette();
        for c in [SegClass::Building, SegClass::Sky, SegClass::Other] {
            assert_eq!(road[c as usize], background, "{c:?}");
        }
        for c in [
            SegClass::Road,
            SegClass::LaneMarking,
            SegClass::Sidewalk,
            SegClass::Vehicle,
            SegClass::Pedestrian,
        ] {
            assert_eq!(road[c as usize], seg[c as usize], "{c:?}");
        }
        assert_eq!(
            segmentation_colours(&[0, 3], VaeTarget::Road),
            [SegClass::Road.palette(), background].concat()
        );
    }

    #[test]
    fn jitter_scales_each_frames_channels_by_its_own_gains_within_the_range() {
        let white = vec![200u8; 3 * 16];
        let frames: Vec<&[u8]> = vec![&white, &white];
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let out = jitter(&frames, 0.8, &mut rng);
        for f in &out {
            // One gain per channel: every pixel of a frame is tinted alike.
            assert!(f.chunks_exact(3).all(|px| px == &f[..3]));
            assert!(f[..3].iter().all(|&v| v >= 40), "{:?}", &f[..3]);
        }
        assert_ne!(out[0][..3], out[1][..3], "each frame draws its own gains");
        let (dark, bright) = out.iter().flat_map(|f| &f[..3]).fold((0, 0), |(d, b), &v| {
            (d + (v < 200) as usize, b + (v > 200) as usize)
        });
        assert!(dark > 0 && bright > 0, "gains below and above 1");
        let mut again = ChaCha8Rng::seed_from_u64(1);
        assert_eq!(jitter(&frames, 0.8, &mut again), out, "seeded");
    }
}
