//! IL on z: C's own form (`o = W [z_t, h_{t-1}] + b`, squashed as [`crate::controller`] does)
//! fitted by gradient descent to the expert's clean actions, with no evolution.
//!
//! It is the ablation that tells whether CMA-ES earns its place: the same frozen V and M, the
//! same controller, the same data the bundle was trained on, and imitation in place of eq. 1's
//! returns. As CIL does, the targets are the expert's own actions before its steering noise
//! (`clean_actions`), while M's state follows the actions the car actually took (`actions`),
//! as it did when the data was driven. A conditional C ([`crate::controller`]'s branches) is
//! fitted with each row's command choosing its branch.
//!
//! The loss is the mean squared error of the two commands the simulator takes, steering and
//! throttle-minus-brake, after the squashing: the quantities the expert chose. The gradient is
//! written out (the model is linear before the squashing), and Adam updates one flat vector
//! in the controller's layout, so the result drives through everything that drives an evolved C.

use std::path::Path;

use anyhow::{Context, Result, ensure};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use sim::Command;

use crate::bundle::Bundle;
use crate::controller::{BRANCHES, OUTPUTS};
use crate::dataset::{Dataset, split_shards};
use crate::fast::LstmState;

/// Rows of imitation data: C's inputs `[z_t, h_{t-1}]`, the expert's clean action and the
/// planner's command at each step.
#[derive(Clone, Debug, Default)]
pub struct Demonstrations {
    /// Row-major, `latent + hidden` numbers a row.
    pub inputs: Vec<f32>,
    pub latent: usize,
    pub hidden: usize,
    /// Steering and throttle-minus-brake, as the expert chose them.
    pub targets: Vec<[f32; 2]>,
    /// [`Command::index`] per row.
    pub commands: Vec<u8>,
}

impl Demonstrations {
    pub fn len(&self) -> usize {
        self.targets.len()
    }

    pub fn is_empty(&self) -> bool {
        self.targets.is_empty()
    }

    fn row(&self, i: usize) -> &[f32] {
        let d = self.latent + self.hidden;
        &self.inputs[i * d..(i + 1) * d]
    }
}

/// Frames encoded per call to V.
const ENCODE_BATCH: usize = 64;

/// C's inputs along the recorded episodes of `shards` of a frame data set: z from `bundle`'s V
/// (its mean), h from its M stepped on the actions the car took. An episode continues across
/// consecutive shards; M's state starts from zero at each episode.
pub fn demonstrations(bundle: &Bundle, data: &Dataset, shards: &[usize]) -> Result<Demonstrations> {
    let (latent, hidden) = (bundle.manifest.memory.latent, bundle.manifest.memory.hidden);
    let side = bundle.image_size();
    let mut out = Demonstrations {
        latent,
        hidden,
        ..Demonstrations::default()
    };
    let mut state = LstmState::zeros(hidden);
    // The shard and episode of the last row read: an episode carries on only into the shard
    // right after it.
    let mut last: Option<(usize, u32)> = None;
    for &s in shards {
        let names = ["frames", "actions", "clean_actions", "command", "episode"];
        let shard = data
            .read_shard_arrays(s, &names)
            .with_context(|| format!("{}: shard {s}", data.dir.display()))?;
        ensure!(
            shard.row_len("frames")? == side * side * 3,
            "{}: the frames are not {side}x{side}x3, the bundle's size",
            data.dir.display()
        );
        let frames = shard.u8("frames")?;
        let actions = shard.f32("actions")?;
        let clean = shard.f32("clean_actions")?;
        let commands = shard.u8("command")?;
        let episodes = shard.u32("episode")?;
        let mut z = Vec::with_capacity(shard.rows * latent);
        for chunk in frames.chunks(ENCODE_BATCH * side * side * 3) {
            let refs: Vec<&[u8]> = chunk.chunks_exact(side * side * 3).collect();
            z.extend(bundle.encoder.encode_mean(&refs)?);
        }
        for i in 0..shard.rows {
            let continues = if i == 0 {
                last.is_some_and(|(prev, episode)| prev + 1 == s && episode == episodes[0])
            } else {
                episodes[i - 1] == episodes[i]
            };
            if !continues {
                state = LstmState::zeros(hidden);
            }
            let zi = &z[i * latent..(i + 1) * latent];
            out.inputs.extend_from_slice(zi);
            out.inputs.extend_from_slice(&state.h);
            out.targets.push([clean[2 * i], clean[2 * i + 1]]);
            ensure!(
                (commands[i] as usize) < BRANCHES,
                "{}: shard {s} row {i} has command {}, which is none of sim::Command's",
                data.dir.display(),
                commands[i]
            );
            out.commands.push(commands[i]);
            bundle
                .memory
                .step(zi, [actions[2 * i], actions[2 * i + 1]], &mut state);
        }
        last = shard.rows.checked_sub(1).map(|i| (s, episodes[i]));
    }
    Ok(out)
}

/// How C is fitted.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct FitOptions {
    /// 1: the paper's C; [`BRANCHES`]: a conditional C, a branch per command.
    pub heads: usize,
    /// C on z alone (the `h` columns left out).
    pub z_only: bool,
    pub epochs: usize,
    pub batch: usize,
    /// Adam's step size.
    pub lr: f32,
    /// The shuffles' seed.
    pub seed: u64,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            heads: 1,
            z_only: false,
            epochs: 100,
            batch: 256,
            lr: 0.003,
            seed: 0,
        }
    }
}

/// A fitted controller and its losses per epoch (mean squared error of steering plus that of
/// throttle-minus-brake).
#[derive(Clone, Debug)]
pub struct Fit {
    /// The flat vector in [`crate::controller`]'s layout.
    pub params: Vec<f32>,
    pub train_loss: Vec<f32>,
    pub held_out_loss: Vec<f32>,
}

/// The controller's layout for these options: inputs a head reads, numbers a head holds.
fn head_size(d: &Demonstrations, opts: &FitOptions) -> (usize, usize) {
    let inputs = if opts.z_only {
        d.latent
    } else {
        d.latent + d.hidden
    };
    (inputs, OUTPUTS * inputs + OUTPUTS)
}

/// The heads that drive under `command`: the first always, and the command's branch too.
fn heads_for(command: u8, heads: usize) -> impl Iterator<Item = usize> {
    let branch =
        (heads > 1 && command as usize != Command::LaneFollow.index()).then_some(command as usize);
    std::iter::once(0).chain(branch)
}

/// C's three outputs for row `i` (pre-squash), as `Controller::outputs` gives them, read
/// straight from the flat vector being fitted (z-only or not) rather than from a controller
/// built at every step.
fn outputs(params: &[f32], d: &Demonstrations, i: usize, opts: &FitOptions) -> [f32; OUTPUTS] {
    let (n, each) = head_size(d, opts);
    let x = &d.row(i)[..n];
    let mut o = [0.0; OUTPUTS];
    for head in heads_for(d.commands[i], opts.heads) {
        let p = &params[head * each..(head + 1) * each];
        for (k, o) in o.iter_mut().enumerate() {
            let w = &p[k * n..(k + 1) * n];
            *o += w.iter().zip(x).map(|(w, x)| w * x).sum::<f32>() + p[OUTPUTS * n + k];
        }
    }
    o
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Row `i`'s loss and its gradient with respect to the three outputs.
fn loss_and_grad(o: [f32; OUTPUTS], target: [f32; 2]) -> (f32, [f32; OUTPUTS]) {
    let steer = o[0].tanh();
    let (t, b) = (sigmoid(o[1]), sigmoid(o[2]));
    let (es, et) = (steer - target[0], t - b - target[1]);
    let grad = [
        2.0 * es * (1.0 - steer * steer),
        2.0 * et * t * (1.0 - t),
        -2.0 * et * b * (1.0 - b),
    ];
    (es * es + et * et, grad)
}

/// Mean loss of `params` over `d`.
pub fn loss(params: &[f32], d: &Demonstrations, opts: &FitOptions) -> f32 {
    if d.is_empty() {
        return f32::NAN;
    }
    let total: f64 = (0..d.len())
        .map(|i| loss_and_grad(outputs(params, d, i, opts), d.targets[i]).0 as f64)
        .sum();
    (total / d.len() as f64) as f32
}

/// Fits C to `train` by Adam on minibatches, from zero (steering straight, neither throttle
/// nor brake), reporting the loss on `held_out` after every epoch.
pub fn fit(train: &Demonstrations, held_out: &Demonstrations, opts: &FitOptions) -> Result<Fit> {
    ensure!(!train.is_empty(), "no demonstrations to imitate");
    ensure!(
        opts.heads == 1 || opts.heads == BRANCHES,
        "C has 1 head or {BRANCHES} (a branch per command), not {}",
        opts.heads
    );
    ensure!(
        opts.batch > 0 && opts.epochs > 0,
        "batch and epochs must be positive"
    );
    let (n, each) = head_size(train, opts);
    let mut params = vec![0.0f32; opts.heads * each];
    let (mut m, mut v) = (vec![0.0f32; params.len()], vec![0.0f32; params.len()]);
    let mut grad = vec![0.0f32; params.len()];
    let (beta1, beta2, eps) = (0.9f32, 0.999f32, 1e-8f32);
    let mut step = 0i32;
    let mut order: Vec<usize> = (0..train.len()).collect();
    let (mut train_loss, mut held_out_loss) = (Vec::new(), Vec::new());
    for epoch in 0..opts.epochs {
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(
            opts.seed.wrapping_add(epoch as u64),
        ));
        for batch in order.chunks(opts.batch) {
            grad.fill(0.0);
            for &i in batch {
                let (_, g) = loss_and_grad(outputs(&params, train, i, opts), train.targets[i]);
                let x = &train.row(i)[..n];
                for head in heads_for(train.commands[i], opts.heads) {
                    let gh = &mut grad[head * each..(head + 1) * each];
                    for k in 0..OUTPUTS {
                        for (gw, &x) in gh[k * n..(k + 1) * n].iter_mut().zip(x) {
                            *gw += g[k] * x;
                        }
                        gh[OUTPUTS * n + k] += g[k];
                    }
                }
            }
            step += 1;
            let scale = 1.0 / batch.len() as f32;
            let (c1, c2) = (1.0 - beta1.powi(step), 1.0 - beta2.powi(step));
            for (((p, g), m), v) in params.iter_mut().zip(&grad).zip(&mut m).zip(&mut v) {
                let g = g * scale;
                *m = beta1 * *m + (1.0 - beta1) * g;
                *v = beta2 * *v + (1.0 - beta2) * g * g;
                *p -= opts.lr * (*m / c1) / ((*v / c2).sqrt() + eps);
            }
        }
        train_loss.push(loss(&params, train, opts));
        held_out_loss.push(loss(&params, held_out, opts));
    }
    ensure!(
        params.iter().all(|p| p.is_finite()),
        "the fit diverged (lower the learning rate)"
    );
    Ok(Fit {
        params,
        train_loss,
        held_out_loss,
    })
}

/// What `model imitate` writes: a controller file that `worker evaluate --controller` reads
/// as it reads an evolution's `best.json`, with how it was fitted.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct ImitationFile {
    /// The table's name for it: "IL on z", "IL on z alone", with "(conditional)" for a
    /// branch per command.
    pub approach: String,
    pub parameters: Vec<f64>,
    /// The bundle whose z and h it reads.
    pub bundle_hash: String,
    #[serde(flatten)]
    pub options: FitOptions,
    /// Rows imitated, and rows of the held-out shards.
    pub rows: usize,
    pub held_out_rows: usize,
    pub train_loss: Vec<f32>,
    pub held_out_loss: Vec<f32>,
    /// The held-out loss of C at zero (straight ahead, no throttle), for scale.
    pub held_out_loss_at_zero: f32,
}

/// The table's name of a controller fitted with `opts`.
pub fn approach(opts: &FitOptions) -> String {
    let base = if opts.z_only {
        "IL on z alone"
    } else {
        "IL on z"
    };
    if opts.heads > 1 {
        format!("{base} (conditional)")
    } else {
        base.to_string()
    }
}

/// Fits C on `data` (its last `held_out` fraction of shards held out) with `bundle`'s V and M,
/// and writes the controller file to `out`.
pub fn imitate(
    bundle: &Bundle,
    data: &Dataset,
    held_out: f64,
    opts: &FitOptions,
    out: &Path,
) -> Result<ImitationFile> {
    let (train_shards, held_shards) = split_shards(data.shards(), held_out)?;
    let train = demonstrations(bundle, data, &train_shards)?;
    let held = demonstrations(bundle, data, &held_shards)?;
    let fit = fit(&train, &held, opts)?;
    let (_, each) = head_size(&train, opts);
    let file = ImitationFile {
        approach: approach(opts),
        parameters: fit.params.iter().map(|&p| p as f64).collect(),
        bundle_hash: bundle.hash().to_string(),
        options: opts.clone(),
        rows: train.len(),
        held_out_rows: held.len(),
        train_loss: fit.train_loss,
        held_out_loss: fit.held_out_loss,
        held_out_loss_at_zero: loss(&vec![0.0; opts.heads * each], &held, opts),
    };
    support::write_json(out, &file)?;
    Ok(file)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::Controller;

    /// Demonstrations whose actions a known controller chose, with commands.
    fn taught_by(
        teacher: &Controller,
        rows: usize,
        latent: usize,
        hidden: usize,
    ) -> Demonstrations {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut d = Demonstrations {
            latent,
            hidden,
            ..Demonstrations::default()
        };
        for i in 0..rows {
            let x: Vec<f32> = (0..latent + hidden)
                .map(|_| rand::Rng::random_range(&mut rng, -1.0..1.0))
                .collect();
            let command = Command::ALL[i % BRANCHES];
            let a = teacher.act(&x[..latent], &x[latent..], command).unwrap();
            d.inputs.extend(&x);
            d.targets.push([a.steer, a.throttle_brake]);
            d.commands.push(command.index() as u8);
        }
        d
    }

    #[test]
    fn the_fit_recovers_a_linear_teacher_and_its_loss_falls() {
        let (latent, hidden) = (6, 4);
        let each = Controller::param_count(latent, hidden);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let w: Vec<f32> = (0..BRANCHES * each)
            .map(|_| rand::Rng::random_range(&mut rng, -0.5..0.5))
            .collect();
        let teacher = Controller::from_flat(&w, latent, hidden).unwrap();
        let train = taught_by(&teacher, 4000, latent, hidden);
        let held_out = taught_by(&teacher, 500, latent, hidden);
        let opts = FitOptions {
            heads: BRANCHES,
            epochs: 40,
            batch: 64,
            ..FitOptions::default()
        };
        let fit = fit(&train, &held_out, &opts).unwrap();
        let untrained = loss(&vec![0.0; BRANCHES * each], &held_out, &opts);
        let last = *fit.held_out_loss.last().unwrap();
        assert!(fit.train_loss[0] > *fit.train_loss.last().unwrap());
        assert!(
            last < untrained / 50.0,
            "held out {last}, untrained {untrained}"
        );
        // The fitted C drives like its teacher on rows it never saw.
        let c = Controller::from_flat(&fit.params, latent, hidden).unwrap();
        for i in 0..held_out.len() {
            let x = held_out.row(i);
            let command = Command::ALL[held_out.commands[i] as usize];
            let a = c.act(&x[..latent], &x[latent..], command).unwrap();
            assert!((a.steer - held_out.targets[i][0]).abs() < 0.1);
        }
    }

    #[test]
    fn one_head_ignores_the_command_and_bad_options_are_refused() {
        let d = Demonstrations {
            inputs: vec![1.0, 0.0, 0.5],
            latent: 2,
            hidden: 1,
            targets: vec![[0.5, 0.5]],
            commands: vec![Command::Left.index() as u8],
        };
        assert_eq!(heads_for(1, 1).collect::<Vec<_>>(), vec![0]);
        assert_eq!(heads_for(1, BRANCHES).collect::<Vec<_>>(), vec![0, 1]);
        assert_eq!(heads_for(0, BRANCHES).collect::<Vec<_>>(), vec![0]);
        let bad = FitOptions {
            heads: 2,
            ..FitOptions::default()
        };
        assert!(fit(&d, &d, &bad).unwrap_err().to_string().contains("not 2"));
        assert!(fit(&Demonstrations::default(), &d, &FitOptions::default()).is_err());
    }
}
