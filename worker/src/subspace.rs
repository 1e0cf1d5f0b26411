//! C searched in the directions its inputs vary along in Town01: the controller subspace.
//!
//! # Why
//!
//! C's output is `W [z, h] + b`. A change of a row of W along a direction `d` of the inputs
//! moves the output by `d . [z, h]`, so wherever Town01's inputs hardly vary along `d`, the
//! training fitness cannot tell such changes apart, and CMA-ES's mean walks along `d` at random
//! (its drift). In a new town the inputs do vary along some of those directions, and the
//! walk steers. Searching W's rows only in the span of the top principal directions of the
//! inputs C sees in Town01 leaves those directions at zero instead: the controller answers to
//! what Town01 taught it and to nothing else, with far fewer numbers to search.
//!
//! # Which inputs
//!
//! `[z_t, h_{t-1}]` along the expert's driving in the collected data set: z the encoder's
//! mean (the latents data set), h M's state after the previous frames and the expert's
//! actions, from zero at each episode's start, exactly as a rollout computes it. The
//! principal directions are those of the inputs' covariance (the mean is the bias's job).
//!
//! # The layout
//!
//! For `k` directions `u_1..u_k` the subspace has `3 k + 3` orthonormal columns in C's flat
//! layout ([`model::controller`]): `u_j` in the block of output `r` for each `r` and `j`
//! (output 0's k columns first), then one unit column per bias. Every vector in it is a
//! controller of the full layout, so workers, evaluation and ensembles treat it as any other.

use anyhow::{Context, Result, ensure};
use coordinator::subspace::{Subspace, principal_directions};
use model::controller::OUTPUTS;
use model::dataset::Dataset;
use model::{Bundle, fast::LstmState};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The subspace and how much of the inputs' variance its directions hold.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ControllerSubspace {
    /// Principal directions of `[z, h]` kept per output.
    pub directions: usize,
    /// Share of the inputs' total variance along them, in [0, 1].
    pub explained: f64,
    /// Input frames the covariance was measured on.
    pub frames: usize,
    /// Flattened, so that the file is one `coordinator serve --subspace` reads.
    #[serde(flatten)]
    pub subspace: Subspace,
}

/// The `directions` principal directions of C's inputs along the expert's driving in
/// `latents` (the encoded data set V and M were trained on), laid out as C's subspace.
pub fn controller_subspace(
    bundle: &Bundle,
    latents: &Dataset,
    directions: usize,
) -> Result<ControllerSubspace> {
    let (latent, hidden) = (bundle.manifest.memory.latent, bundle.manifest.memory.hidden);
    let n = latent + hidden;
    ensure!(
        (1..=n).contains(&directions),
        "a controller subspace needs 1 to {n} directions (latent {latent} + hidden {hidden}), not {directions}"
    );
    let inputs = input_statistics(bundle, latents, None)?;
    let frames = inputs.frames;
    ensure!(
        frames > n,
        "{} holds {frames} frames, too few to measure the covariance of {n} controller inputs",
        latents.dir.display()
    );
    let covariance = inputs.covariance;
    let (top, share) = principal_directions(&covariance, n, directions)
        .context("finding the principal directions of the controller's inputs")?;
    let full = bundle.controller_params();
    let mut columns = Vec::with_capacity(OUTPUTS * directions + OUTPUTS);
    for r in 0..OUTPUTS {
        for u in &top {
            let mut c = vec![0.0; full];
            c[r * n..(r + 1) * n].copy_from_slice(u);
            columns.push(c);
        }
    }
    for r in 0..OUTPUTS {
        let mut c = vec![0.0; full];
        c[OUTPUTS * n + r] = 1.0;
        columns.push(c);
    }
    Ok(ControllerSubspace {
        directions,
        explained: share,
        frames,
        subspace: Subspace::new(columns)?,
    })
}

/// What one weather's frames of a data set hold on average.
#[derive(Clone, Debug, PartialEq)]
pub struct WeatherMean {
    pub frames: usize,
    /// C's input `[z_t, h_{t-1}]`.
    pub input: Vec<f64>,
    /// The expert's action (steer, throttle_brake).
    pub expert: [f64; 2],
}

/// The mean of C's inputs `[z_t, h_{t-1}]` and of the expert's actions over each weather's
/// frames of `latents`, by preset id, with `data` the frames data set the latents were encoded
/// from.
pub fn mean_inputs_by_weather(
    bundle: &Bundle,
    latents: &Dataset,
    data: &Dataset,
) -> Result<BTreeMap<u8, WeatherMean>> {
    let weathers = weather_labels(latents, data)?;
    Ok(input_statistics(bundle, latents, Some(&weathers))?.weather_means)
}

/// C's raw outputs `W m_w + b` at each weather's mean input `m_w` (as
/// [`mean_inputs_by_weather`] measures it, and beside it): the steady part of its answer to
/// each light.
pub fn mean_outputs_by_weather(
    bundle: &Bundle,
    controller: &model::Controller,
    latents: &Dataset,
    data: &Dataset,
) -> Result<BTreeMap<u8, (WeatherMean, [f32; OUTPUTS])>> {
    let latent = bundle.manifest.memory.latent;
    Ok(mean_inputs_by_weather(bundle, latents, data)?
        .into_iter()
        .map(|(w, m)| {
            let x: Vec<f32> = m.input.iter().map(|&v| v as f32).collect();
            let o = controller.outputs(&x[..latent], &x[latent..], sim::Command::LaneFollow);
            (w, (m, o))
        })
        .collect())
}

/// Each latent row's weather, read from the frames data set it was encoded from, shard by
/// shard; the two must hold the same episodes in the same order.
fn weather_labels(latents: &Dataset, data: &Dataset) -> Result<Vec<u8>> {
    ensure!(
        latents.shards() == data.shards(),
        "{} has {} shards and {} has {}: the latents were not encoded from these frames",
        latents.dir.display(),
        latents.shards(),
        data.dir.display(),
        data.shards()
    );
    let mut labels = Vec::with_capacity(data.rows());
    for i in 0..data.shards() {
        let frames = data.read_shard_arrays(i, &["weather", "episode"])?;
        let encoded = latents.read_shard_arrays(i, &["episode"])?;
        ensure!(
            frames.u32("episode")? == encoded.u32("episode")?,
            "shard {i} of {} and of {} hold different episodes: the latents were not encoded from these frames",
            latents.dir.display(),
            data.dir.display()
        );
        labels.extend_from_slice(frames.u8("weather")?);
    }
    Ok(labels)
}

/// What [`controller_subspace`] measures of C's inputs.
struct InputStatistics {
    /// `n x n`, row-major, both triangles.
    covariance: Vec<f64>,
    frames: usize,
    /// Each weather's means, when the frames' weathers are given.
    weather_means: BTreeMap<u8, WeatherMean>,
}

/// The covariance of `[z_t, h_{t-1}]` over every frame of `latents`, and with `weathers` (one
/// per frame, in order) each weather's mean input.
fn input_statistics(
    bundle: &Bundle,
    latents: &Dataset,
    weathers: Option<&[u8]>,
) -> Result<InputStatistics> {
    let (latent, hidden) = (bundle.manifest.memory.latent, bundle.manifest.memory.hidden);
    let n = latent + hidden;
    let mut sum = vec![0.0f64; n];
    let mut outer = vec![0.0f64; n * n];
    let mut x = vec![0.0f64; n];
    let mut state = LstmState::zeros(hidden);
    let mut episode = None;
    let mut frames = 0;
    let mut by_weather: BTreeMap<u8, WeatherMean> = BTreeMap::new();
    for i in 0..latents.shards() {
        let shard = latents.read_shard(i)?;
        let (mu, actions, ids) = (
            shard.f32("mu")?,
            shard.f32("actions")?,
            shard.u32("episode")?,
        );
        ensure!(
            mu.len() == ids.len() * latent,
            "{} shard {i}: latents of {} numbers per frame, the bundle's V gives {latent}",
            latents.dir.display(),
            mu.len() / ids.len().max(1)
        );
        for (row, &id) in ids.iter().enumerate() {
            if episode != Some(id) {
                state = LstmState::zeros(hidden);
                episode = Some(id);
            }
            let z = &mu[row * latent..(row + 1) * latent];
            for (xi, v) in x.iter_mut().zip(z.iter().chain(&state.h)) {
                *xi = *v as f64;
            }
            if let Some(w) = weathers.and_then(|w| w.get(frames)) {
                let sums = by_weather.entry(*w).or_insert_with(|| WeatherMean {
                    frames: 0,
                    input: vec![0.0; n],
                    expert: [0.0; 2],
                });
                sums.input.iter_mut().zip(&x).for_each(|(a, b)| *a += b);
                sums.expert[0] += f64::from(actions[2 * row]);
                sums.expert[1] += f64::from(actions[2 * row + 1]);
                sums.frames += 1;
            }
            for (a, &xa) in x.iter().enumerate() {
                sum[a] += xa;
                // The lower triangle only: the eigensolver reads no more.
                for (o, &xb) in outer[a * n..a * n + a + 1].iter_mut().zip(&x) {
                    *o += xa * xb;
                }
            }
            bundle
                .memory
                .step(z, [actions[2 * row], actions[2 * row + 1]], &mut state);
            frames += 1;
        }
    }
    let count = frames.max(1) as f64;
    for a in 0..n {
        for b in 0..=a {
            let c = outer[a * n + b] / count - (sum[a] / count) * (sum[b] / count);
            outer[a * n + b] = c;
            outer[b * n + a] = c;
        }
    }
    if let Some(w) = weathers {
        ensure!(
            w.len() == frames,
            "{} holds {frames} latent rows but its frames data set labels {} with a weather",
            latents.dir.display(),
            w.len()
        );
    }
    let weather_means = by_weather
        .into_iter()
        .map(|(w, mut m)| {
            let count = m.frames as f64;
            m.input.iter_mut().for_each(|v| *v /= count);
            m.expert = m.expert.map(|v| v / count);
            (w, m)
        })
        .collect();
    Ok(InputStatistics {
        covariance: outer,
        frames,
        weather_means,
    })
}
