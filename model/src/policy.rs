//! The driving policy: frozen V + M and one controller C, stepped frame by frame.
//!
//! Per step t: `z_t` from V(frame_t), `a_t = C(z_t, h_{t-1})` (under the planner's last
//! command, for a conditional C), then M advances its state on
//! `[z_t, a_t]` to give `h_t` for the next step. z is the encoder's mean, or, with
//! [`BatchedPolicy::sampling_z`], a draw from V's posterior `N(mu, sigma)` as in the paper's
//! eq. 2, with noise seeded per episode: either way an episode is a pure function of the
//! controller and its seeds.

use std::sync::Arc;

use anyhow::{Result, bail, ensure};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::bundle::Bundle;
use crate::controller::{Action, Controller};
use crate::fast::LstmState;
use sim::Command;

/// One episode's policy.
pub struct Policy {
    bundle: Arc<Bundle>,
    controller: Controller,
    state: LstmState,
    command: Command,
}

impl Policy {
    /// A policy from a bundle and a flat controller vector (layout: [`crate::controller`]).
    pub fn new(bundle: Arc<Bundle>, params: &[f32]) -> Result<Self> {
        let controller = bundle.controller(params)?;
        let state = LstmState::zeros(bundle.manifest.memory.hidden);
        Ok(Self {
            bundle,
            controller,
            state,
            command: Command::LaneFollow,
        })
    }

    /// The planner's command from now on (a one-head C ignores it; "follow the lane" until
    /// told otherwise).
    pub fn set_command(&mut self, command: Command) {
        self.command = command;
    }

    /// Starts a new episode (zero LSTM state, "follow the lane").
    pub fn reset(&mut self) {
        self.state = LstmState::zeros(self.bundle.manifest.memory.hidden);
        self.command = Command::LaneFollow;
    }

    /// The action for one frame (`side x side x 3` bytes, row-major, side = the bundle's size).
    pub fn step(&mut self, frame: &[u8]) -> Result<Action> {
        let z = self.bundle.encoder.encode_mean(&[frame])?;
        advance(
            &self.bundle,
            &self.controller,
            self.command,
            &mut self.state,
            &z,
            0,
        )
    }

    /// [`Policy::step`] on a simulator frame, checking its size first.
    pub fn step_frame(&mut self, frame: &sim::Frame) -> Result<Action> {
        check_frame(&self.bundle, frame)?;
        self.step(&frame.rgb)
    }

    /// The LSTM state carried between steps.
    pub fn state(&self) -> &LstmState {
        &self.state
    }
}

impl From<Action> for sim::Action {
    fn from(a: Action) -> Self {
        sim::Action::new(a.steer, a.throttle_brake)
    }
}

/// A clear error when the camera does not render at the bundle's size.
fn check_frame(bundle: &Bundle, frame: &sim::Frame) -> Result<()> {
    let s = bundle.image_size();
    ensure!(
        frame.width == s && frame.height == s,
        "the camera frame is {}x{}, the model bundle takes {s}x{s} (set the camera to CameraConfig::sized({s}, {s}))",
        frame.width,
        frame.height
    );
    Ok(())
}

/// K episodes stepped together: one batched V call per step, then M and C per episode. Gives
/// bit-identical actions to K separate [`Policy`]s (see `fast`'s note on tiles).
pub struct BatchedPolicy {
    bundle: Arc<Bundle>,
    controllers: Vec<Controller>,
    states: Vec<LstmState>,
    /// The planner's command per episode, as last given.
    commands: Vec<Command>,
    /// One noise stream per episode when z is drawn from V's posterior; `None`: z is its mean.
    draws: Option<Vec<ChaCha8Rng>>,
}

impl BatchedPolicy {
    /// One episode per controller vector (the vectors may differ: K candidates at once).
    pub fn new(bundle: Arc<Bundle>, params: &[&[f32]]) -> Result<Self> {
        let mut controllers = Vec::with_capacity(params.len());
        for (i, p) in params.iter().enumerate() {
            controllers.push(
                bundle
                    .controller(p)
                    .map_err(|e| e.context(format!("episode {i}")))?,
            );
        }
        let states = vec![LstmState::zeros(bundle.manifest.memory.hidden); params.len()];
        let commands = vec![Command::LaneFollow; params.len()];
        Ok(Self {
            bundle,
            controllers,
            states,
            commands,
            draws: None,
        })
    }

    /// Draws each step's z from V's posterior, `mu + sigma * eps` (the paper's eq. 2), instead
    /// of taking its mean; episode i's noise comes from `seeds[i]`. A regulariser while C
    /// evolves: a controller that only works on the exact means does not survive the draws.
    pub fn sampling_z(mut self, seeds: &[u64]) -> Result<Self> {
        ensure!(
            seeds.len() == self.len(),
            "{} noise seeds given for {} episodes",
            seeds.len(),
            self.len()
        );
        self.draws = Some(
            seeds
                .iter()
                .map(|&s| ChaCha8Rng::seed_from_u64(s))
                .collect(),
        );
        Ok(self)
    }

    pub fn len(&self) -> usize {
        self.controllers.len()
    }

    pub fn is_empty(&self) -> bool {
        self.controllers.is_empty()
    }

    /// Starts episode `i` again (zero LSTM state, "follow the lane"; its noise stream, if
    /// any, runs on).
    pub fn reset(&mut self, i: usize) {
        self.states[i] = LstmState::zeros(self.bundle.manifest.memory.hidden);
        self.commands[i] = Command::LaneFollow;
    }

    /// The planner's command for episode `i` from its next step on (a one-head C ignores it).
    pub fn set_command(&mut self, i: usize, command: Command) {
        self.commands[i] = command;
    }

    /// One step of every episode that has a frame; `None` marks an episode that is over (its
    /// state is left as it is and its action is `None`).
    pub fn step(&mut self, frames: &[Option<&[u8]>]) -> Result<Vec<Option<Action>>> {
        if frames.len() != self.len() {
            bail!("{} frames given for {} episodes", frames.len(), self.len());
        }
        let live: Vec<usize> = (0..frames.len()).filter(|&i| frames[i].is_some()).collect();
        let batch: Vec<&[u8]> = live.iter().filter_map(|&i| frames[i]).collect();
        let z = match &mut self.draws {
            None => self.bundle.encoder.encode_mean(&batch)?,
            Some(draws) => {
                let both = self.bundle.encoder.encode(&batch)?;
                let l = self.bundle.manifest.memory.latent;
                let mut z = Vec::with_capacity(live.len() * l);
                for (&i, row) in live.iter().zip(both.chunks_exact(2 * l)) {
                    let (mu, logvar) = row.split_at(l);
                    z.extend(mu.iter().zip(logvar).map(|(&m, &lv)| {
                        let eps: f32 = StandardNormal.sample(&mut draws[i]);
                        m + (0.5 * lv).exp() * eps
                    }));
                }
                z
            }
        };
        let mut out = vec![None; frames.len()];
        for (j, &i) in live.iter().enumerate() {
            let a = advance(
                &self.bundle,
                &self.controllers[i],
                self.commands[i],
                &mut self.states[i],
                &z,
                j,
            )
            .map_err(|e| e.context(format!("episode {i}")))?;
            out[i] = Some(a);
        }
        Ok(out)
    }

    /// [`BatchedPolicy::step`] on simulator frames, checking their sizes first.
    pub fn step_frames(&mut self, frames: &[Option<&sim::Frame>]) -> Result<Vec<Option<Action>>> {
        for f in frames.iter().flatten() {
            check_frame(&self.bundle, f)?;
        }
        let rgb: Vec<Option<&[u8]>> = frames.iter().map(|f| f.map(|f| f.rgb.as_slice())).collect();
        self.step(&rgb)
    }

    pub fn state(&self, i: usize) -> &LstmState {
        &self.states[i]
    }
}

/// C on `(z_t, h_{t-1})` under `command`, then M's step on `[z_t, a_t]`.
fn advance(
    bundle: &Bundle,
    c: &Controller,
    command: Command,
    state: &mut LstmState,
    z: &[f32],
    j: usize,
) -> Result<Action> {
    let l = bundle.manifest.memory.latent;
    let z = &z[j * l..(j + 1) * l];
    ensure!(
        z.iter().all(|v| v.is_finite()),
        "the encoder gave a non-finite latent"
    );
    let a = c.act(z, &state.h, command)?;
    bundle.memory.step(z, [a.steer, a.throttle_brake], state);
    Ok(a)
}
