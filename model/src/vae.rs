//! V: the variational autoencoder of paper section III-A, in candle (used for training).
//!
//! Encoder: four convolutions (kernel 4, stride 2, ReLU), then dense heads for the mean and the
//! log-variance of z. Decoder: a dense layer back to the last feature map, three transposed
//! convolutions (kernel 4, stride 2, ReLU) and a last one (kernel 6, stride 2) with a sigmoid.
//! Weights use PyTorch's layouts: conv `[out, in, k, k]`, transposed conv `[in, out, k, k]`,
//! dense `[out, in]`; the flatten before the heads is in `(channel, row, column)` order.

use std::path::Path;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::config::{KERNEL, LAST_DECODER_KERNEL, STRIDE, VaeConfig};
use crate::params::Params;

pub struct Vae {
    pub config: VaeConfig,
    pub params: Params,
    enc: Vec<(Tensor, Tensor)>,
    mu: (Tensor, Tensor),
    logvar: (Tensor, Tensor),
    dec_fc: (Tensor, Tensor),
    dec: Vec<(Tensor, Tensor)>,
}

/// The terms of the VAE loss (paper eq. 4), averaged over the frames of a batch.
#[derive(Clone, Copy, Debug)]
pub struct VaeLoss {
    /// Squared error summed over pixels and channels (values in [0, 1]).
    pub reconstruction: f32,
    /// KL(N(mu, sigma) || N(0, I)) summed over the latent dimensions.
    pub kl: f32,
    /// What is minimised: reconstruction + max(kl, free bits).
    pub total: f32,
}

impl Vae {
    /// A freshly initialised VAE; the same seed gives the same weights.
    pub fn new(config: &VaeConfig, seed: u64) -> Result<Self> {
        config.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let params = Params::new();
        let c = config.channels;
        let ins = [3, c[0], c[1], c[2]];
        let mut enc = Vec::new();
        for i in 0..4 {
            let fan = (ins[i] * KERNEL * KERNEL) as f32;
            let b = 1.0 / fan.sqrt();
            let w = params.uniform(
                &mut rng,
                &format!("enc.{i}.weight"),
                &[c[i], ins[i], KERNEL, KERNEL],
                b,
            )?;
            let bias = params.uniform(&mut rng, &format!("enc.{i}.bias"), &[c[i]], b)?;
            enc.push((w, bias));
        }
        let flat = config.flat();
        let l = config.latent;
        let dense = |rng: &mut ChaCha8Rng,
                     name: &str,
                     out: usize,
                     inp: usize|
         -> Result<(Tensor, Tensor)> {
            let b = 1.0 / (inp as f32).sqrt();
            Ok((
                params.uniform(rng, &format!("{name}.weight"), &[out, inp], b)?,
                params.uniform(rng, &format!("{name}.bias"), &[out], b)?,
            ))
        };
        let mu = dense(&mut rng, "mu", l, flat)?;
        let logvar = dense(&mut rng, "logvar", l, flat)?;
        let dec_fc = dense(&mut rng, "dec_fc", flat, l)?;
        let dec_io = [(c[3], c[2]), (c[2], c[1]), (c[1], c[0]), (c[0], 3)];
        let mut dec = Vec::new();
        for (i, &(cin, cout)) in dec_io.iter().enumerate() {
            let k = if i == 3 { LAST_DECODER_KERNEL } else { KERNEL };
            let b = 1.0 / ((cout * k * k) as f32).sqrt();
            let w = params.uniform(&mut rng, &format!("dec.{i}.weight"), &[cin, cout, k, k], b)?;
            let bias = params.uniform(&mut rng, &format!("dec.{i}.bias"), &[cout], b)?;
            dec.push((w, bias));
        }
        Ok(Self {
            config: config.clone(),
            params,
            enc,
            mu,
            logvar,
            dec_fc,
            dec,
        })
    }

    /// Reads `vae.json` + `vae.safetensors` from a directory (see [`Vae::save`]).
    pub fn load(dir: &Path) -> Result<Self> {
        let config: VaeConfig = support::read_json(&dir.join(VAE_CONFIG))?;
        let vae = Self::new(&config, 0)
            .with_context(|| format!("config {}", dir.join(VAE_CONFIG).display()))?;
        vae.params.load(&dir.join(VAE_WEIGHTS))?;
        Ok(vae)
    }

    /// Writes `vae.json` and `vae.safetensors` into `dir` (created if needed).
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        support::write_json(&dir.join(VAE_CONFIG), &self.config)?;
        self.params.save(&dir.join(VAE_WEIGHTS))
    }

    /// Named weights, for the fast inference path.
    pub fn weight(&self, name: &str) -> Result<Tensor> {
        self.params
            .tensors()
            .remove(name)
            .with_context(|| format!("VAE has no tensor `{name}`"))
    }

    /// Mean and log-variance of q(z | frames); `x` is `[batch, side, side, 3]` (NHWC, as
    /// [`inputs_to_tensor`] makes it) in [0, 1]. Uses the batched NHWC convolutions of
    /// [`crate::conv`] (fast to train).
    pub fn encode(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let mut h = x.clone();
        for (w, b) in &self.enc {
            h = crate::conv::relu(&crate::conv::conv2d(&h, w, b, STRIDE)?)?;
        }
        // The heads' weights expect PyTorch's (channel, y, x) flatten; ours is (y, x, channel).
        let (s, c) = (self.config.encoder_sides()[4], self.config.channels[3]);
        let nhwc = |w: &Tensor| -> Result<Tensor> {
            let l = w.dim(0)?;
            Ok(w.reshape((l, c, s, s))?
                .permute((0, 2, 3, 1))?
                .reshape((l, s * s * c))?)
        };
        let h = h.flatten_from(1)?;
        let mu = h
            .matmul(&nhwc(&self.mu.0)?.t()?)?
            .broadcast_add(&self.mu.1)?;
        let logvar = h
            .matmul(&nhwc(&self.logvar.0)?.t()?)?
            .broadcast_add(&self.logvar.1)?;
        Ok((mu, logvar))
    }

    /// [`Vae::encode`] with candle's own conv2d on NCHW input (`[batch, 3, side, side]`, see
    /// [`frames_to_nchw`]): the reference the other paths are checked against.
    pub fn encode_native(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let mut h = x.clone();
        for (w, b) in &self.enc {
            h = h
                .conv2d(w, 0, STRIDE, 1, 1)?
                .broadcast_add(&b.reshape((1, (), 1, 1))?)?
                .relu()?;
        }
        let h = h.flatten_from(1)?;
        let mu = h.matmul(&self.mu.0.t()?)?.broadcast_add(&self.mu.1)?;
        let logvar = h
            .matmul(&self.logvar.0.t()?)?
            .broadcast_add(&self.logvar.1)?;
        Ok((mu, logvar))
    }

    /// Reconstructed frames `[batch, side, side, 3]` (NHWC) in (0, 1) from latents
    /// `[batch, latent]`.
    pub fn decode(&self, z: &Tensor) -> Result<Tensor> {
        let side = self.config.encoder_sides()[4];
        let h = z
            .matmul(&self.dec_fc.0.t()?)?
            .broadcast_add(&self.dec_fc.1)?;
        let h = h.reshape(((), self.config.channels[3], side, side))?;
        let mut h = h.permute((0, 2, 3, 1))?.contiguous()?;
        for (i, (w, b)) in self.dec.iter().enumerate() {
            h = crate::conv::conv_transpose2d(&h, w, b, STRIDE)?;
            h = if i < 3 {
                crate::conv::relu(&h)?
            } else {
                candle_nn::ops::sigmoid(&h)?
            };
        }
        Ok(h)
    }

    /// [`Vae::decode`] on latents held as plain numbers: `z` is `n` rows of the latent size,
    /// the result `n` pictures of `side x side x 3` values in (0, 1), row-major.
    pub fn decode_rows(&self, z: &[f32]) -> Result<Vec<f32>> {
        let l = self.config.latent;
        anyhow::ensure!(
            l > 0 && z.len().is_multiple_of(l),
            "{} latent values are not whole rows of {l}",
            z.len()
        );
        let z = Tensor::from_slice(z, (z.len() / l, l), &Device::Cpu)?;
        Ok(self.decode(&z)?.flatten_all()?.to_vec1()?)
    }

    /// The loss of paper eq. 4 on a batch, with World Models' free bits: the KL term is
    /// `max(kl, kl_tolerance * latent)`, so that it stops pulling once it is small enough.
    /// With `rng`, z is sampled by the reparameterisation trick; without, z = mu (evaluation).
    pub fn loss(
        &self,
        x: &Tensor,
        kl_tolerance: f32,
        rng: Option<&mut ChaCha8Rng>,
    ) -> Result<(Tensor, VaeLoss)> {
        self.loss_to(x, x, kl_tolerance, rng)
    }

    /// [`Vae::loss`] with the decoder scored against `target` instead of the input itself
    /// (same shape; e.g. the frame's segmentation in colours).
    pub fn loss_to(
        &self,
        x: &Tensor,
        target: &Tensor,
        kl_tolerance: f32,
        rng: Option<&mut ChaCha8Rng>,
    ) -> Result<(Tensor, VaeLoss)> {
        let batch = x.dim(0)?;
        let (mu, logvar) = self.encode(x)?;
        let z = match rng {
            Some(rng) => {
                let eps: Vec<f32> = (0..mu.elem_count())
                    .map(|_| StandardNormal.sample(rng))
                    .collect();
                let eps = Tensor::from_vec(eps, mu.dims(), &Device::Cpu)?;
                (&mu + (logvar.affine(0.5, 0.0)?.exp()? * eps)?)?
            }
            None => mu.clone(),
        };
        let recon = self.decode(&z)?;
        let rec = (recon - target)?
            .sqr()?
            .sum_all()?
            .affine(1.0 / batch as f64, 0.0)?;
        let kl = kl_to_standard_normal(&mu, &logvar)?.mean_all()?;
        let floor = (kl_tolerance * self.config.latent as f32) as f64;
        let kl_term = kl.maximum(floor)?;
        let total = (&rec + kl_term)?;
        let report = VaeLoss {
            reconstruction: rec.to_scalar::<f32>()?,
            kl: kl.to_scalar::<f32>()?,
            total: total.to_scalar::<f32>()?,
        };
        Ok((total, report))
    }
}

pub const VAE_CONFIG: &str = "vae.json";
pub const VAE_WEIGHTS: &str = "vae.safetensors";

/// KL(N(mu, exp(logvar)) || N(0, I)) per row, summed over the latent dimensions.
pub fn kl_to_standard_normal(mu: &Tensor, logvar: &Tensor) -> Result<Tensor> {
    let t = ((logvar.exp()? + mu.sqr()?)? - logvar)?.affine(0.5, -0.5)?;
    Ok(t.sum(1)?)
}

/// Frames (`H x W x 3` bytes each, row-major, as the simulator gives them) as the
/// `[batch, H, W, 3]` (NHWC) tensor in [0, 1], each byte over 255: the decoder's targets.
pub fn frames_to_tensor(frames: &[&[u8]], side: usize) -> Result<Tensor> {
    to_tensor(frames, side)
}

/// Frames as V's encoder takes them (NHWC, see [`input_pixels`]), for [`Vae::encode`].
pub fn inputs_to_tensor(frames: &[&[u8]], config: &VaeConfig) -> Result<Tensor> {
    to_tensor(frames, config.image_size)
}

/// The same inputs as a `[batch, 3, H, W]` (NCHW) tensor, for [`Vae::encode_native`].
pub fn frames_to_nchw(frames: &[&[u8]], config: &VaeConfig) -> Result<Tensor> {
    Ok(inputs_to_tensor(frames, config)?
        .permute((0, 3, 1, 2))?
        .contiguous()?)
}

fn to_tensor(frames: &[&[u8]], side: usize) -> Result<Tensor> {
    let n = side * side * 3;
    let mut data = Vec::with_capacity(frames.len() * n);
    for (b, f) in frames.iter().enumerate() {
        anyhow::ensure!(
            f.len() == n,
            "frame {b} has {} bytes, expected {side}x{side}x3 = {n}",
            f.len()
        );
        input_pixels(f, &mut data);
    }
    Ok(Tensor::from_vec(
        data,
        (frames.len(), side, side, 3),
        &Device::Cpu,
    )?)
}

/// Appends one frame's bytes (`H x W x 3`, row-major, square) to `out` as V's first
/// convolution sees them, each over 255. Every inference path and training use this one
/// function so that they see bit-identical inputs.
pub fn input_pixels(frame: &[u8], out: &mut Vec<f32>) {
    out.extend(frame.iter().map(|&v| v as f32 / 255.0));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_inputs_are_the_bytes_over_255() {
        let f: Vec<u8> = (0..=255).collect();
        let mut got = Vec::new();
        input_pixels(&f, &mut got);
        assert!(got.iter().zip(&f).all(|(&x, &v)| x == v as f32 / 255.0));
    }

    #[test]
    fn a_config_reads_as_old_bundles_wrote_it_and_refuses_a_v_of_another_kind() {
        let old = r#"{"image_size":64,"latent":128,"channels":[32,64,128,256]}"#;
        assert_eq!(
            serde_json::from_str::<VaeConfig>(old).unwrap(),
            VaeConfig::small()
        );
        let auto = r#"{"image_size":64,"latent":128,"channels":[32,64,128,256],"exposure":"auto"}"#;
        let e = serde_json::from_str::<VaeConfig>(auto)
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown field `exposure`"), "{e}");
    }
}
