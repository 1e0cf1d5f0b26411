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
//! # Blind to the training weathers
//!
//! Each training weather shifts the mean of `[z, h]` by its own offset `d`, and a linear C
//! answers a shift of its inputs with a steady `W d`: a steering offset that keeps the car
//! beside its lane. Town01's fitness never asks `W d` to vanish. With the frames data set
//! the latents came from ([`controller_subspace`]'s `weather_blind`), the differences between
//! the weathers' mean inputs are projected out of the covariance before its principal
//! directions are taken, so every controller in the subspace gives the same output for each
//! training weather's mean input.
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
    /// The weathers (preset ids) whose mean inputs every controller in the subspace answers
    /// alike: the span of their differences is left out. Empty unless weather-blind.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub blind_to_weathers: Vec<u8>,
    /// Flattened, so that the file is one `coordinator serve --subspace` reads.
    #[serde(flatten)]
    pub subspace: Subspace,
}

/// The `directions` principal directions of C's inputs along the expert's driving in
/// `latents` (the encoded data set V and M were trained on), laid out as C's subspace. With
/// `weather_blind`, the frames data set `latents` was encoded from (its `weather` labels each
/// row), the directions along which the inputs' mean differs between its weathers are
/// removed first.
pub fn controller_subspace(
    bundle: &Bundle,
    latents: &Dataset,
    directions: usize,
    weather_blind: Option<&Dataset>,
) -> Result<ControllerSubspace> {
    let (latent, hidden) = (bundle.manifest.memory.latent, bundle.manifest.memory.hidden);
    let n = latent + hidden;
    ensure!(
        (1..=n).contains(&directions),
        "a controller subspace needs 1 to {n} directions (latent {latent} + hidden {hidden}), not {directions}"
    );
    let weathers = weather_blind
        .map(|data| weather_labels(latents, data))
        .transpose()?;
    let inputs = input_statistics(bundle, latents, weathers.as_deref())?;
    let frames = inputs.frames;
    ensure!(
        frames > n,
        "{} holds {frames} frames, too few to measure the covariance of {n} controller inputs",
        latents.dir.display()
    );
    let mut covariance = inputs.covariance;
    let total = trace(&covariance, n);
    let mut blind_to_weathers = Vec::new();
    if let Some(data) = weather_blind {
        ensure!(
            inputs.weather_means.len() >= 2,
            "a weather-blind subspace needs frames of two weathers or more; {} holds only weather {:?}",
            data.dir.display(),
            inputs.weather_means.keys().collect::<Vec<_>>()
        );
        let means: Vec<&Vec<f64>> = inputs.weather_means.values().map(|m| &m.input).collect();
        let differences: Vec<Vec<f64>> = means[1..]
            .iter()
            .map(|m| m.iter().zip(means[0]).map(|(a, b)| a - b).collect())
            .collect();
        let basis = orthonormal_basis(&differences);
        ensure!(
            directions <= n - basis.len(),
            "a weather-blind subspace keeps at most {} directions ({n} inputs less the {} that separate the weathers' means), not {directions}",
            n - basis.len(),
            basis.len()
        );
        project_off(&mut covariance, n, &basis);
        blind_to_weathers = inputs.weather_means.keys().copied().collect();
    }
    let (top, share) = principal_directions(&covariance, n, directions)
        .context("finding the principal directions of the controller's inputs")?;
    // The share of the inputs' own variance, not of what the projection left.
    let explained = share * trace(&covariance, n) / total;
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
        explained,
        frames,
        blind_to_weathers,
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
/// each light, which a weather-blind subspace makes the same for every training weather.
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
            let o = controller.outputs(&x[..latent], &x[latent..]);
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

/// An orthonormal basis of the span of `vectors` (Gram-Schmidt, twice for accuracy); a vector
/// already in the span of those before it adds nothing.
fn orthonormal_basis(vectors: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let mut basis: Vec<Vec<f64>> = Vec::new();
    for v in vectors {
        let size = dot(v, v).sqrt();
        let mut r = v.clone();
        for _ in 0..2 {
            for q in &basis {
                let c = dot(&r, q);
                r.iter_mut().zip(q).for_each(|(a, b)| *a -= c * b);
            }
        }
        let left = dot(&r, &r).sqrt();
        if size > 0.0 && left > 1e-9 * size {
            basis.push(r.into_iter().map(|a| a / left).collect());
        }
    }
    basis
}

/// Replaces the `n x n` covariance `C` by `P C P`, `P = I - sum q q'` for the orthonormal
/// `basis`: the covariance of the inputs with their parts along the basis taken out.
fn project_off(covariance: &mut [f64], n: usize, basis: &[Vec<f64>]) {
    for q in basis {
        let v: Vec<f64> = (0..n)
            .map(|a| dot(&covariance[a * n..(a + 1) * n], q))
            .collect();
        let s = dot(q, &v);
        for a in 0..n {
            for b in 0..n {
                covariance[a * n + b] += -q[a] * v[b] - v[a] * q[b] + s * q[a] * q[b];
            }
        }
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn trace(covariance: &[f64], n: usize) -> f64 {
    (0..n).map(|a| covariance[a * n + a]).sum()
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_basis_is_orthonormal_and_drops_what_is_already_spanned() {
        let vectors = vec![
            vec![3.0, 0.0, 4.0],
            vec![1.0, 1.0, 0.0],
            vec![6.0, 0.0, 8.0], // along the first
            vec![4.0, 1.0, 4.0], // the sum of the first two
        ];
        let basis = orthonormal_basis(&vectors);
        assert_eq!(basis.len(), 2);
        for (i, a) in basis.iter().enumerate() {
            for (j, b) in basis.iter().enumerate() {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((dot(a, b) - want).abs() < 1e-12, "{basis:?}");
            }
        }
        assert!(orthonormal_basis(&[vec![0.0; 3]]).is_empty());
    }

    #[test]
    fn a_projected_covariance_has_no_variance_along_the_basis_and_keeps_the_rest() {
        // Inputs x = (a, b, a + b) with var a = 4, var b = 1, independent.
        let n = 3;
        let c = vec![4.0, 0.0, 4.0, 0.0, 1.0, 1.0, 4.0, 1.0, 5.0];
        let q = {
            let s = 2f64.sqrt();
            vec![1.0 / s, 0.0, 1.0 / s]
        };
        let mut p = c.clone();
        project_off(&mut p, n, std::slice::from_ref(&q));
        // Along q nothing is left, in both directions of the matrix.
        for a in 0..n {
            assert!(dot(&p[a * n..(a + 1) * n], &q).abs() < 1e-12, "{p:?}");
        }
        // Along a direction orthogonal to q the variance is the same as before.
        let u = {
            let s = 2f64.sqrt();
            vec![1.0 / s, 0.0, -1.0 / s]
        };
        let quad = |m: &[f64], v: &[f64]| {
            (0..n)
                .map(|a| v[a] * dot(&m[a * n..(a + 1) * n], v))
                .sum::<f64>()
        };
        assert!((quad(&p, &u) - quad(&c, &u)).abs() < 1e-12);
        assert!(quad(&c, &q) > 1.0);
        for a in 0..n {
            for b in 0..n {
                assert!((p[a * n + b] - p[b * n + a]).abs() < 1e-12);
            }
        }
    }
}
