//! M: the memory of paper section III-B, in candle (used for training).
//!
//! One LSTM layer on `[z_t, a_t]` (PyTorch's weight names and gate order i, f, g, o) and a dense
//! head giving the mean and log-variance of the Gaussian of z_{t+1}. The loss is paper eq. 6:
//! KL(predicted Gaussian || the encoder's Gaussian of the next frame).
//!
//! The head predicts the mean as a change: `mean(z_{t+1}) = z_t + head(h_t)`. Why: at 10 Hz
//! consecutive frames are close, so the naive predictor "z_{t+1} = z_t" is already a strong
//! baseline. Starting from it, M only has to learn what changes; trained from scratch to predict
//! the whole of z, it took many epochs to get as good as the baseline on simulator data.

use std::path::Path;

use anyhow::{Context, Result, ensure};
use candle_core::{D, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::config::MemoryConfig;
use crate::params::Params;

pub struct Memory {
    pub config: MemoryConfig,
    pub params: Params,
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
    head_w: Tensor,
    head_b: Tensor,
}

pub const MEMORY_CONFIG: &str = "memory.json";
pub const MEMORY_WEIGHTS: &str = "memory.safetensors";

/// A batch of training windows, all `[batch, time, ...]`: the encoder's Gaussian of frame t
/// (its mean `z` is M's input), the action at t, and the encoder's Gaussian of frame t + 1.
pub struct Window {
    pub z: Tensor,
    pub logvar: Tensor,
    pub action: Tensor,
    pub next_mu: Tensor,
    pub next_logvar: Tensor,
}

impl Memory {
    pub fn new(config: &MemoryConfig, seed: u64) -> Result<Self> {
        config.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let params = Params::new();
        let (h, inp, l) = (config.hidden, config.input(), config.latent);
        let b = 1.0 / (h as f32).sqrt();
        let w_ih = params.uniform(&mut rng, "lstm.weight_ih", &[4 * h, inp], b)?;
        let w_hh = params.uniform(&mut rng, "lstm.weight_hh", &[4 * h, h], b)?;
        let b_ih = params.uniform(&mut rng, "lstm.bias_ih", &[4 * h], b)?;
        let b_hh = params.uniform(&mut rng, "lstm.bias_hh", &[4 * h], b)?;
        let head_w = params.uniform(&mut rng, "head.weight", &[2 * l, h], b)?;
        let head_b = params.uniform(&mut rng, "head.bias", &[2 * l], b)?;
        Ok(Self {
            config: config.clone(),
            params,
            w_ih,
            w_hh,
            b_ih,
            b_hh,
            head_w,
            head_b,
        })
    }

    pub fn load(dir: &Path) -> Result<Self> {
        let config: MemoryConfig = support::read_json(&dir.join(MEMORY_CONFIG))?;
        let m = Self::new(&config, 0)
            .with_context(|| format!("config {}", dir.join(MEMORY_CONFIG).display()))?;
        m.params.load(&dir.join(MEMORY_WEIGHTS))?;
        Ok(m)
    }

    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        support::write_json(&dir.join(MEMORY_CONFIG), &self.config)?;
        self.params.save(&dir.join(MEMORY_WEIGHTS))
    }

    pub fn weight(&self, name: &str) -> Result<Tensor> {
        self.params
            .tensors()
            .remove(name)
            .with_context(|| format!("memory has no tensor `{name}`"))
    }

    /// One LSTM step: `x` is `[batch, latent + action]`, `(h, c)` are `[batch, hidden]`.
    pub fn step(&self, x: &Tensor, h: &Tensor, c: &Tensor) -> Result<(Tensor, Tensor)> {
        let gates = (x.matmul(&self.w_ih.t()?)?.broadcast_add(&self.b_ih)?
            + h.matmul(&self.w_hh.t()?)?.broadcast_add(&self.b_hh)?)?;
        let g = gates.chunk(4, 1)?;
        let i = candle_nn::ops::sigmoid(&g[0])?;
        let f = candle_nn::ops::sigmoid(&g[1])?;
        let cell = g[2].tanh()?;
        let o = candle_nn::ops::sigmoid(&g[3])?;
        let c = ((f * c)? + (i * cell)?)?;
        let h = (o * c.tanh()?)?;
        Ok((h, c))
    }

    /// Predicted mean and log-variance of z_{t+1} for every step of a window.
    /// The inputs carry no gradient, so slicing them per step keeps backward linear in time
    /// (slicing a gradient-carrying tensor per step would make it quadratic).
    pub fn predict(&self, z: &Tensor, action: &Tensor) -> Result<(Tensor, Tensor)> {
        let (batch, time, _) = z.dims3()?;
        let x = Tensor::cat(&[z, action], 2)?;
        let mut h = Tensor::zeros(
            (batch, self.config.hidden),
            candle_core::DType::F32,
            z.device(),
        )?;
        let mut c = h.clone();
        let mut hs = Vec::with_capacity(time);
        for t in 0..time {
            let xt = x.narrow(1, t, 1)?.squeeze(1)?;
            (h, c) = self.step(&xt, &h, &c)?;
            hs.push(h.clone());
        }
        let hs = Tensor::stack(&hs, 1)?; // [batch, time, hidden]
        let out = hs
            .broadcast_matmul(&self.head_w.t()?)?
            .broadcast_add(&self.head_b)?;
        let l = self.config.latent;
        let mean = (z + out.narrow(D::Minus1, 0, l)?)?;
        Ok((mean, out.narrow(D::Minus1, l, l)?))
    }

    /// Paper eq. 6 averaged over batch and time (summed over latent dimensions).
    pub fn loss(&self, w: &Window) -> Result<Tensor> {
        ensure!(
            w.z.dim(2)? == self.config.latent,
            "latent size differs from the memory's"
        );
        let (mu, logvar) = self.predict(&w.z, &w.action)?;
        gaussian_kl(&mu, &logvar, &w.next_mu, &w.next_logvar)?
            .mean_all()
            .map_err(Into::into)
    }
}

/// KL(N(mu_p, var_p) || N(mu_q, var_q)) summed over the last dimension, with diagonal
/// Gaussians given by mean and log-variance.
pub fn gaussian_kl(mu_p: &Tensor, lv_p: &Tensor, mu_q: &Tensor, lv_q: &Tensor) -> Result<Tensor> {
    let var_ratio = (lv_p - lv_q)?.exp()?;
    let diff2 = ((mu_p - mu_q)?.sqr()? / lv_q.exp()?)?;
    let t = (((var_ratio + diff2)? - (lv_p - lv_q)?)?).affine(0.5, -0.5)?;
    Ok(t.sum(D::Minus1)?)
}

/// The same KL for the naive predictor "z_{t+1} = z_t": it predicts the next frame's Gaussian
/// to be the current frame's. M has to beat this.
pub fn naive_loss(w: &Window) -> Result<Tensor> {
    gaussian_kl(&w.z, &w.logvar, &w.next_mu, &w.next_logvar)?
        .mean_all()
        .map_err(Into::into)
}
