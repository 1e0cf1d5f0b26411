//! C: the linear controller of paper eq. 5, `o = W [z_t, h_{t-1}] + b`, and its parameter layout.
//!
//! # The flat parameter vector (the one CMA-ES candidates follow)
//!
//! `W` is `3 x (latent + hidden)`, stored row-major (row = output, columns = `z_t` then
//! `h_{t-1}`), followed by `b` (3 numbers):
//!
//! ```text
//! [ W[0][0..latent+hidden], W[1][..], W[2][..], b[0], b[1], b[2] ]
//! ```
//!
//! At paper sizes (latent 128, hidden 256) that is 3 x (128 + 256) + 3 = 1155 numbers.
//!
//! # From three outputs to the simulator's two commands
//!
//! The paper's three outputs are steering, acceleration and brake; the simulator takes steering
//! and one combined throttle/brake value (negative = brake). We squash and combine:
//!
//! - `steer = tanh(o_0)`, in (-1, 1);
//! - `throttle = sigmoid(o_1)`, `brake = sigmoid(o_2)`, each in (0, 1);
//! - `throttle_brake = throttle - brake`, in (-1, 1): positive accelerates, negative brakes.
//!
//! The difference (rather than "whichever is larger") keeps the map smooth, which suits CMA-ES.

use anyhow::{Result, bail};

/// The two commands the simulator takes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Action {
    /// Steering in [-1, 1].
    pub steer: f32,
    /// Throttle (positive) or brake (negative) in [-1, 1].
    pub throttle_brake: f32,
}

/// Number of controller outputs (steering, acceleration, brake).
pub const OUTPUTS: usize = 3;

#[derive(Clone, Debug, PartialEq)]
pub struct Controller {
    latent: usize,
    hidden: usize,
    /// `OUTPUTS x (latent + hidden)` row-major, then `OUTPUTS` biases: the flat layout itself.
    params: Vec<f32>,
}

impl Controller {
    /// Length of the flat parameter vector: `3 * (latent + hidden) + 3`.
    pub fn param_count(latent: usize, hidden: usize) -> usize {
        OUTPUTS * (latent + hidden) + OUTPUTS
    }

    /// A controller from a flat vector in the layout of this module's docs.
    pub fn from_flat(params: &[f32], latent: usize, hidden: usize) -> Result<Self> {
        let want = Self::param_count(latent, hidden);
        if params.len() != want {
            bail!(
                "controller parameter vector has {} numbers, expected {want} = 3 x ({latent} + {hidden}) + 3",
                params.len()
            );
        }
        if let Some(i) = params.iter().position(|v| !v.is_finite()) {
            bail!("controller parameter {i} is {} (not finite)", params[i]);
        }
        Ok(Self {
            latent,
            hidden,
            params: params.to_vec(),
        })
    }

    pub fn flat(&self) -> &[f32] {
        &self.params
    }

    /// The three raw outputs `W [z, h] + b`.
    pub fn outputs(&self, z: &[f32], h: &[f32]) -> [f32; OUTPUTS] {
        debug_assert_eq!(z.len(), self.latent);
        debug_assert_eq!(h.len(), self.hidden);
        let cols = self.latent + self.hidden;
        let bias = &self.params[OUTPUTS * cols..];
        let mut out = [0f32; OUTPUTS];
        for (r, o) in out.iter_mut().enumerate() {
            let row = &self.params[r * cols..(r + 1) * cols];
            *o = dot(&row[..self.latent], z) + dot(&row[self.latent..], h) + bias[r];
        }
        out
    }

    /// The action for latent `z_t` and LSTM hidden state `h_{t-1}`.
    pub fn act(&self, z: &[f32], h: &[f32]) -> Result<Action> {
        let o = self.outputs(z, h);
        let a = squash(o);
        if !a.steer.is_finite() || !a.throttle_brake.is_finite() {
            bail!("controller produced a non-finite action {a:?} (inputs not finite?)");
        }
        Ok(a)
    }
}

/// The three outputs mapped to the two commands (see the module docs).
pub fn squash(o: [f32; OUTPUTS]) -> Action {
    let sigmoid = |x: f32| 1.0 / (1.0 + (-x).exp());
    Action {
        steer: o[0].tanh(),
        throttle_brake: sigmoid(o[1]) - sigmoid(o[2]),
    }
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_size_is_1155() {
        assert_eq!(Controller::param_count(128, 256), 1155);
    }

    #[test]
    fn layout_is_w_row_major_then_b() {
        let (l, h) = (2, 3);
        let mut p = vec![0f32; Controller::param_count(l, h)];
        p[1] = 1.0; // W[0][1]: steer reads z[1]
        p[5 + 4] = 2.0; // W[1][4]: throttle reads h[2]
        p[15 + 2] = -1.0; // b[2]: brake bias
        let c = Controller::from_flat(&p, l, h).unwrap();
        assert_eq!(c.outputs(&[0.0, 0.5], &[0.0, 0.0, 1.0]), [0.5, 2.0, -1.0]);
        let a = c.act(&[0.0, 0.5], &[0.0, 0.0, 1.0]).unwrap();
        assert!((a.steer - 0.5f32.tanh()).abs() < 1e-6);
        assert!(a.throttle_brake > 0.0 && a.throttle_brake < 1.0);
    }

    #[test]
    fn wrong_length_and_nan_are_errors() {
        let e = Controller::from_flat(&[0.0; 10], 128, 256)
            .unwrap_err()
            .to_string();
        assert!(e.contains("1155"), "{e}");
        let mut p = vec![0f32; 1155];
        p[7] = f32::NAN;
        let e = Controller::from_flat(&p, 128, 256).unwrap_err().to_string();
        assert!(e.contains("parameter 7"), "{e}");
    }
}
