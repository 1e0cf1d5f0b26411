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
//! # C on z alone
//!
//! A vector of `3 x latent + 3` numbers is a controller that sees z alone, the "V model only"
//! agent of the World Models ablation: `[W_z[0][..], W_z[1][..], W_z[2][..], b]`. It is the
//! controller of the full layout whose `h` columns are zero, and [`Controller::from_flat`]
//! stores it that way, so everything downstream drives either kind alike. Fewer parameters,
//! and none on M's state, which a new town can take where Town01 never did.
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

    /// Length of the flat parameter vector of a controller on z alone: `3 * latent + 3`.
    pub fn z_only_param_count(latent: usize) -> usize {
        OUTPUTS * latent + OUTPUTS
    }

    /// Whether `n` numbers are a controller for these sizes: on `[z, h]`, or on z alone.
    pub fn accepts(n: usize, latent: usize, hidden: usize) -> bool {
        n == Self::param_count(latent, hidden) || n == Self::z_only_param_count(latent)
    }

    /// A controller from a flat vector in either layout of this module's docs.
    pub fn from_flat(params: &[f32], latent: usize, hidden: usize) -> Result<Self> {
        let want = Self::param_count(latent, hidden);
        if !Self::accepts(params.len(), latent, hidden) {
            bail!(
                "controller parameter vector has {} numbers, expected {want} = 3 x ({latent} + {hidden}) + 3 (or {} = 3 x {latent} + 3 for a controller on z alone)",
                params.len(),
                Self::z_only_param_count(latent)
            );
        }
        if let Some(i) = params.iter().position(|v| !v.is_finite()) {
            bail!("controller parameter {i} is {} (not finite)", params[i]);
        }
        let params = if params.len() == want {
            params.to_vec()
        } else {
            let mut full = vec![0f32; want];
            for r in 0..OUTPUTS {
                let row = &params[r * latent..(r + 1) * latent];
                let at = r * (latent + hidden);
                full[at..at + latent].copy_from_slice(row);
            }
            full[OUTPUTS * (latent + hidden)..].copy_from_slice(&params[OUTPUTS * latent..]);
            full
        };
        Ok(Self {
            latent,
            hidden,
            params,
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
    fn a_controller_on_z_alone_is_the_full_one_with_zero_h_columns() {
        let (l, h) = (2, 3);
        // W_z rows [1, 2], [3, 4], [5, 6]; b = [7, 8, 9].
        let z_only: Vec<f32> = (1..=9).map(|v| v as f32).collect();
        assert_eq!(z_only.len(), Controller::z_only_param_count(l));
        let c = Controller::from_flat(&z_only, l, h).unwrap();
        assert_eq!(
            c.flat(),
            [
                1., 2., 0., 0., 0., 3., 4., 0., 0., 0., 5., 6., 0., 0., 0., 7., 8., 9.
            ]
        );
        // The state of M, however large, moves none of its outputs.
        let z = [1.0, 0.5];
        assert_eq!(c.outputs(&z, &[0.0; 3]), c.outputs(&z, &[9.0, -9.0, 9.0]));
        assert_eq!(c.outputs(&z, &[0.0; 3]), [9.0, 13.0, 17.0]);
        assert!(Controller::accepts(9, l, h) && Controller::accepts(18, l, h));
        assert!(!Controller::accepts(10, l, h));
    }

    #[test]
    fn wrong_length_and_nan_are_errors() {
        let e = Controller::from_flat(&[0.0; 10], 128, 256)
            .unwrap_err()
            .to_string();
        assert!(e.contains("1155") && e.contains("387"), "{e}");
        let mut p = vec![0f32; 1155];
        p[7] = f32::NAN;
        let e = Controller::from_flat(&p, 128, 256).unwrap_err().to_string();
        assert!(e.contains("parameter 7"), "{e}");
    }
}
