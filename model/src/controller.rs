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
//! # A conditional C: one branch per command
//!
//! The benchmark's turns need C to know what the route planner says at the next junction
//! ([`sim::Command`]). A conditional C holds four heads of the layout above, one after the
//! other in the flat vector: the lane-follow head, then a branch for "turn left", "turn right"
//! and "go straight" ([`sim::Command::index`] order). The lane-follow head drives whenever the
//! command is "follow the lane"; under another command, that command's branch is added to it:
//!
//! ```text
//! o = H_follow [z, h]                      (follow the lane)
//! o = H_follow [z, h] + H_command [z, h]   (turn left, turn right, go straight)
//! ```
//!
//! As CIL branches its network after a shared trunk, the lane keeping is shared and each
//! branch learns only what its command changes: an evolution started from zero branches starts
//! from the lane keeper at every junction, and with zero branches a conditional C drives
//! exactly as the one-head C of its first head. Each branch reads the same inputs as the first
//! head; a conditional C on z alone is four z-only heads (`4 x (3 x latent + 3)` numbers).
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
use sim::Command;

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

/// Heads of a conditional C: lane follow, then one branch per junction command.
pub const BRANCHES: usize = Command::ALL.len();

#[derive(Clone, Debug, PartialEq)]
pub struct Controller {
    latent: usize,
    hidden: usize,
    /// 1 (the paper's C) or [`BRANCHES`] (a conditional C).
    heads: usize,
    /// Per head, `OUTPUTS x (latent + hidden)` row-major, then `OUTPUTS` biases: the flat
    /// layout itself.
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

    /// The heads and the length of each for a vector of `n` numbers, in the order tried: the
    /// paper's C on `[z, h]`, on z alone, then the conditional C of each layout.
    fn layout(n: usize, latent: usize, hidden: usize) -> Option<(usize, usize)> {
        let (full, z) = (
            Self::param_count(latent, hidden),
            Self::z_only_param_count(latent),
        );
        [(1, full), (1, z), (BRANCHES, full), (BRANCHES, z)]
            .into_iter()
            .find(|&(heads, each)| heads * each == n)
    }

    /// Whether `n` numbers are a controller for these sizes: on `[z, h]` or on z alone, with
    /// one head or a branch per command.
    pub fn accepts(n: usize, latent: usize, hidden: usize) -> bool {
        Self::layout(n, latent, hidden).is_some()
    }

    /// A controller from a flat vector in any layout of this module's docs.
    pub fn from_flat(params: &[f32], latent: usize, hidden: usize) -> Result<Self> {
        let want = Self::param_count(latent, hidden);
        let Some((heads, each)) = Self::layout(params.len(), latent, hidden) else {
            let z = Self::z_only_param_count(latent);
            bail!(
                "controller parameter vector has {} numbers, expected {want} = 3 x ({latent} + {hidden}) + 3 (or {z} = 3 x {latent} + 3 for a controller on z alone, or {} or {} for a conditional one of {BRANCHES} heads)",
                params.len(),
                BRANCHES * want,
                BRANCHES * z
            );
        };
        if let Some(i) = params.iter().position(|v| !v.is_finite()) {
            bail!("controller parameter {i} is {} (not finite)", params[i]);
        }
        let params = if each == want {
            params.to_vec()
        } else {
            let mut full = vec![0f32; heads * want];
            for (head, from) in full.chunks_exact_mut(want).zip(params.chunks_exact(each)) {
                for r in 0..OUTPUTS {
                    let row = &from[r * latent..(r + 1) * latent];
                    let at = r * (latent + hidden);
                    head[at..at + latent].copy_from_slice(row);
                }
                head[OUTPUTS * (latent + hidden)..].copy_from_slice(&from[OUTPUTS * latent..]);
            }
            full
        };
        Ok(Self {
            latent,
            hidden,
            heads,
            params,
        })
    }

    pub fn flat(&self) -> &[f32] {
        &self.params
    }

    /// Whether it has a branch per command (a conditional C), or one head (the paper's C).
    pub fn is_conditional(&self) -> bool {
        self.heads > 1
    }

    /// The three raw outputs under `command` (see the module docs; a one-head C ignores it).
    pub fn outputs(&self, z: &[f32], h: &[f32], command: Command) -> [f32; OUTPUTS] {
        let mut out = self.head(0, z, h);
        if self.is_conditional() && command != Command::LaneFollow {
            let branch = self.head(command.index(), z, h);
            for (o, b) in out.iter_mut().zip(branch) {
                *o += b;
            }
        }
        out
    }

    /// Head `k`'s `W [z, h] + b`.
    fn head(&self, k: usize, z: &[f32], h: &[f32]) -> [f32; OUTPUTS] {
        debug_assert_eq!(z.len(), self.latent);
        debug_assert_eq!(h.len(), self.hidden);
        let cols = self.latent + self.hidden;
        let head = &self.params[k * (OUTPUTS * cols + OUTPUTS)..][..OUTPUTS * cols + OUTPUTS];
        let bias = &head[OUTPUTS * cols..];
        let mut out = [0f32; OUTPUTS];
        for (r, o) in out.iter_mut().enumerate() {
            let row = &head[r * cols..(r + 1) * cols];
            *o = dot(&row[..self.latent], z) + dot(&row[self.latent..], h) + bias[r];
        }
        out
    }

    /// The action for latent `z_t` and LSTM hidden state `h_{t-1}` under the planner's
    /// `command`.
    pub fn act(&self, z: &[f32], h: &[f32], command: Command) -> Result<Action> {
        let o = self.outputs(z, h, command);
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
        assert_eq!(
            c.outputs(&[0.0, 0.5], &[0.0, 0.0, 1.0], Command::LaneFollow),
            [0.5, 2.0, -1.0]
        );
        let a = c.act(&[0.0, 0.5], &[0.0, 0.0, 1.0], Command::Left).unwrap();
        assert!((a.steer - 0.5f32.tanh()).abs() < 1e-6);
        assert!(a.throttle_brake > 0.0 && a.throttle_brake < 1.0);
    }

    const F: Command = Command::LaneFollow;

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
        assert_eq!(
            c.outputs(&z, &[0.0; 3], F),
            c.outputs(&z, &[9.0, -9.0, 9.0], F)
        );
        assert_eq!(c.outputs(&z, &[0.0; 3], F), [9.0, 13.0, 17.0]);
        assert!(Controller::accepts(9, l, h) && Controller::accepts(18, l, h));
        assert!(!Controller::accepts(10, l, h));
    }

    #[test]
    fn a_branch_adds_to_the_follow_head_under_its_command_only() {
        let (l, h) = (2, 3);
        let n = Controller::param_count(l, h);
        let mut p = vec![0f32; BRANCHES * n];
        p[15] = 0.25; // the follow head's steering bias
        p[n + 15] = 1.0; // "turn left" adds 1 to it
        p[2 * n + 15] = -1.0; // "turn right" takes 1 from it
        p[3 * n + 16] = 0.5; // "go straight" adds to the throttle instead
        let c = Controller::from_flat(&p, l, h).unwrap();
        assert!(c.is_conditional());
        let o = |cmd| c.outputs(&[0.0; 2], &[0.0; 3], cmd);
        assert_eq!(o(Command::LaneFollow), [0.25, 0.0, 0.0]);
        assert_eq!(o(Command::Left), [1.25, 0.0, 0.0]);
        assert_eq!(o(Command::Right), [-0.75, 0.0, 0.0]);
        assert_eq!(o(Command::Straight), [0.25, 0.5, 0.0]);
        // Four z-only heads expand head by head.
        let z_only = vec![1f32; BRANCHES * Controller::z_only_param_count(l)];
        let c = Controller::from_flat(&z_only, l, h).unwrap();
        assert!(c.is_conditional() && c.flat().len() == BRANCHES * n);
        assert_eq!(c.outputs(&[1.0, 1.0], &[5.0; 3], Command::Right), [6.0; 3]);
    }

    #[test]
    fn with_zero_branches_a_conditional_c_is_its_follow_head_bit_for_bit() {
        let (l, h) = (4, 5);
        let n = Controller::param_count(l, h);
        let head: Vec<f32> = (0..n)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.13)
            .collect();
        let mut branched = head.clone();
        branched.resize(BRANCHES * n, 0.0);
        let (one, four) = (
            Controller::from_flat(&head, l, h).unwrap(),
            Controller::from_flat(&branched, l, h).unwrap(),
        );
        let z = [0.3, -1.7, 2.2, -0.01];
        let hh = [0.9, -0.4, 0.0, 0.05, -3.0];
        for cmd in Command::ALL {
            let (a, b) = (one.outputs(&z, &hh, cmd), four.outputs(&z, &hh, cmd));
            assert_eq!(a.map(f32::to_bits), b.map(f32::to_bits), "{cmd}");
        }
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
