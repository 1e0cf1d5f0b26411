//! An experiment: everything a run computes, as one typed, nested value kept in a TOML file
//! (`worker/experiments/*.toml`; the keys are in docs/experiment-reference.md).
//!
//! ```text
//! seed
//! models      sizes, data, vae, memory          what V and M are and what they learn from
//! evolution   cma, controller, fitness, ...     how C is searched for, and on what episodes
//! ensemble    members, select, validation       how many evolutions, and which are averaged
//! agent       governor                          what stands between C and the car when scored
//! evaluation  tasks                             what the benchmark drives
//! ```
//!
//! A file may name a `base` and override parts of it ([`file`]). Each stage of the pipeline
//! reads a part of the experiment ([`Experiment::collect_part`] and its siblings), and its
//! output is keyed by that part, so that a change reruns only the stages it touches.

pub mod file;

use crate::controller::member_seed;
use crate::driving::fitness::DrivingConfig;
use anyhow::{Result, ensure};
use model::Bundle;
use model::train_vae::VaeTarget;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use sim::benchmark::Task;

pub use file::{Loaded, load, load_embedded, load_named};

/// Everything a run computes. Its settings that were chosen by a measurement say so in the
/// experiment files, beside their values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Experiment {
    /// Seeds every random draw: the data, V's and M's training, and the evolution (ensemble
    /// member k's with `seed + 1000 k`).
    pub seed: u64,
    pub models: Models,
    pub evolution: Evolution,
    pub ensemble: EnsembleSpec,
    pub agent: Agent,
    pub evaluation: EvaluationSpec,
}

/// V and M: their sizes, the expert driving they learn from, and how they are trained.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Models {
    pub sizes: Sizes,
    pub data: Data,
    pub vae: VaeTraining,
    pub memory: MemoryTraining,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sizes {
    /// The camera frames' side in pixels (square).
    pub image_size: usize,
    /// z's length.
    pub latent: usize,
    /// V's encoder channels, layer by layer (the decoder mirrors them).
    pub channels: [usize; 4],
    /// M's LSTM state.
    pub hidden: usize,
}

/// The expert driving V and M learn from (Town01, the training weathers, CoRL2017 traffic,
/// the expert's noise injection).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Data {
    /// Simulated hours of driving (10 frames a second).
    pub hours: f64,
    /// Each episode draws every surface with its colour scaled by gains of its own in
    /// [1 - J, 1 + J] per channel ([`sim::EnvConfig::material_jitter`]; 0: off).
    pub material_jitter: f32,
    /// Each episode draws the pavement's colour a share in [0, B] of the way to the asphalt's
    /// ([`sim::EnvConfig::pavement_blend`]; 0: off).
    pub pavement_blend: f32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VaeTraining {
    pub epochs: usize,
    pub batch: usize,
    /// Training frames' channels scaled by random gains in [1 - J, 1 + J]
    /// ([`model::train_vae::VaeTrainOptions::colour_jitter`]; 0: off).
    pub colour_jitter: f32,
    /// What the decoder draws: `frame` (the paper's VAE), `segmentation` or `road`.
    pub target: VaeTarget,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MemoryTraining {
    pub epochs: usize,
    /// Steps per training window (M takes one optimiser step per 32 windows).
    pub seq: usize,
}

/// C's evolution by CMA-ES, through an in-process coordinator and local workers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Evolution {
    /// Candidates per generation (lambda).
    pub population: usize,
    pub generations: u64,
    /// Episodes per candidate and generation; a candidate's fitness is their mean return.
    pub episodes: usize,
    /// The initial step size.
    pub sigma0: f64,
    pub cma: Cma,
    pub controller: ControllerSpec,
    /// The training episodes and their scoring, as the workers receive it.
    pub fitness: DrivingConfig,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cma {
    pub parents: Parents,
    /// A diagonal covariance (separable CMA-ES) instead of the full one.
    pub separable: bool,
}

/// How CMA-ES picks each generation's parents.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Parents {
    /// The paper's: the best 20 %, equally weighted.
    Paper,
    /// Hansen's: the best half, with logarithmic weights.
    Standard,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerSpec {
    /// What C reads: `z_and_h` (the paper's `[z, h]`) or `z` (V's z alone).
    pub inputs: ControllerInputs,
    /// Whether C hears the route planner's command: `ignored` (the paper's C) or `branches`
    /// (a conditional C, a branch per command added to the lane-follow head:
    /// [`model::controller`]), which has four times the numbers.
    pub commands: Commands,
    /// Search C only in the span of the top K principal directions of its inputs in Town01,
    /// per output ([`crate::subspace`]): 3 K + 3 numbers. Absent: the whole space.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub subspace: Option<usize>,
}

/// What C reads ([`model::controller`]'s two layouts).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControllerInputs {
    /// The paper's eq. 5: `W [z_t, h_{t-1}] + b`.
    #[default]
    ZAndH,
    /// `W z_t + b`, the World Models ablation's "V model only".
    Z,
}

/// What C makes of the planner's command ([`sim::Command`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Commands {
    /// The paper's C: it drives the same under any command.
    Ignored,
    /// A conditional C: the lane-follow head, plus one branch per junction command.
    Branches,
}

/// Several evolutions of C on the same V and M, averaged ([`crate::controller::Ensemble`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnsembleSpec {
    /// Evolutions, member k with seed `seed + 1000 k`; 1 is the single evolution.
    pub members: usize,
    /// Average only the N members that drove Town01's validation copies best
    /// ([`crate::validation`]), never looking at the benchmark. Absent: all of them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub select: Option<usize>,
    /// Copies of the validation town driven in weathers neither training nor the benchmark
    /// uses, beside the 4 in the training weathers.
    pub validation_other_weather_copies: u32,
}

/// What stands between C and the car when the agent is scored (the validation and the
/// evaluation; the evolution's own is `evolution.fitness.governor_kmh`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Agent {
    /// A speed governor: C's throttle is cut at this speed (km/h) and above, its braking let
    /// through. Absent: the paper's C alone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub governor_kmh: Option<f32>,
}

/// What the benchmark drives: the tasks, each in all four conditions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvaluationSpec {
    pub tasks: Vec<Task>,
}

impl Experiment {
    /// What no run can compute, each error naming its key.
    pub fn check(&self) -> Result<()> {
        let m = &self.models;
        ensure!(
            m.sizes.image_size >= 16 && m.sizes.image_size.is_multiple_of(16),
            "models.sizes.image_size {} is not a multiple of 16 (V halves it four times)",
            m.sizes.image_size
        );
        for (key, v) in [
            ("models.sizes.latent", m.sizes.latent),
            ("models.sizes.hidden", m.sizes.hidden),
            ("models.vae.epochs", m.vae.epochs),
            ("models.vae.batch", m.vae.batch),
            ("models.memory.epochs", m.memory.epochs),
            ("models.memory.seq", m.memory.seq),
            ("evolution.episodes", self.evolution.episodes),
            ("ensemble.members", self.ensemble.members),
        ] {
            ensure!(v >= 1, "{key} is {v}: it must be at least 1");
        }
        ensure!(
            m.sizes.channels.iter().all(|&c| c >= 1),
            "models.sizes.channels {:?} has a layer of no channel",
            m.sizes.channels
        );
        ensure!(
            m.data.hours.is_finite() && m.data.hours > 0.0,
            "models.data.hours {} is not a positive number",
            m.data.hours
        );
        for (key, v, top) in [
            ("models.data.material_jitter", m.data.material_jitter, 1.0),
            ("models.vae.colour_jitter", m.vae.colour_jitter, 1.0),
        ] {
            ensure!(
                (0.0..top).contains(&v),
                "{key} {v} is not a number in [0, 1)"
            );
        }
        ensure!(
            (0.0..=1.0).contains(&m.data.pavement_blend),
            "models.data.pavement_blend {} is not a number in [0, 1]",
            m.data.pavement_blend
        );
        let e = &self.evolution;
        ensure!(
            e.population >= 2,
            "evolution.population {} is too small: CMA-ES needs at least 2 candidates",
            e.population
        );
        ensure!(
            e.generations >= 1,
            "evolution.generations is 0: evolve at least one"
        );
        ensure!(
            e.sigma0.is_finite() && e.sigma0 > 0.0,
            "evolution.sigma0 {} is not a positive number",
            e.sigma0
        );
        if let Some(k) = e.controller.subspace {
            ensure!(
                k >= 1,
                "evolution.controller.subspace is 0: give it 1 direction or more, or leave it out"
            );
            ensure!(
                e.controller.inputs == ControllerInputs::ZAndH,
                "evolution.controller.subspace is measured on C's inputs [z, h]: it needs evolution.controller.inputs = \"z_and_h\""
            );
            ensure!(
                e.controller.commands == Commands::Ignored,
                "evolution.controller.subspace spans one head: it needs evolution.controller.commands = \"ignored\""
            );
        }
        e.fitness
            .check()
            .map_err(|err| anyhow::anyhow!("evolution.fitness: {err}"))?;
        if let Some(n) = self.ensemble.select {
            ensure!(
                (1..=self.ensemble.members).contains(&n),
                "ensemble.select keeps the best {n} of {} members: it must be 1 to {}",
                self.ensemble.members,
                self.ensemble.members
            );
        }
        ensure!(
            self.ensemble.validation_other_weather_copies <= 64,
            "ensemble.validation_other_weather_copies {} is more than 64",
            self.ensemble.validation_other_weather_copies
        );
        if let Some(g) = self.agent.governor_kmh {
            ensure!(
                g.is_finite() && g > 0.0,
                "agent.governor_kmh {g} is not a positive number of km/h"
            );
        }
        ensure!(
            !self.evaluation.tasks.is_empty(),
            "evaluation.tasks is empty: name at least one task"
        );
        Ok(())
    }

    /// The length of the vectors the evolution searches for `bundle` (before any subspace).
    pub fn controller_dimension(&self, bundle: &Bundle) -> usize {
        let head = match self.evolution.controller.inputs {
            ControllerInputs::ZAndH => bundle.controller_params(),
            ControllerInputs::Z => bundle.z_only_controller_params(),
        };
        match self.evolution.controller.commands {
            Commands::Ignored => head,
            Commands::Branches => model::controller::BRANCHES * head,
        }
    }

    /// The evolution seed of ensemble member `k`.
    pub fn member_seed(&self, k: usize) -> u64 {
        member_seed(self.seed, k)
    }

    /// What the data's collection reads.
    pub fn collect_part(&self) -> Value {
        json!({
            "seed": self.seed,
            "models.sizes.image_size": self.models.sizes.image_size,
            "models.data": self.models.data,
        })
    }

    /// What V's training reads, beyond the data.
    pub fn vae_part(&self) -> Value {
        let s = &self.models.sizes;
        json!({
            "seed": self.seed,
            "models.sizes.latent": s.latent,
            "models.sizes.channels": s.channels,
            "models.vae": self.models.vae,
        })
    }

    /// What M's training reads, beyond the encoded data.
    pub fn memory_part(&self) -> Value {
        json!({
            "seed": self.seed,
            "models.sizes.hidden": self.models.sizes.hidden,
            "models.memory": self.models.memory,
        })
    }

    /// What the search subspace reads, beyond the bundle.
    pub fn subspace_part(&self) -> Value {
        json!({ "evolution.controller": self.evolution.controller })
    }

    /// What ensemble member `k`'s evolution reads, beyond the bundle (and the subspace).
    pub fn evolve_part(&self, k: usize) -> Value {
        json!({ "evolution": self.evolution, "member seed": self.member_seed(k) })
    }

    /// What a drive of the agent in the validation town reads, beyond its controller.
    pub fn validate_part(&self) -> Value {
        json!({
            "ensemble.validation_other_weather_copies": self.ensemble.validation_other_weather_copies,
            "agent": self.agent,
        })
    }

    /// What the agent as averaged reads, beyond the members' evolutions and validations: the
    /// ensemble and what stands between C and the car.
    pub fn average_part(&self) -> Value {
        json!({ "ensemble": self.ensemble, "agent": self.agent })
    }

    /// What the evaluation of the averaged agent reads, beyond the members.
    pub fn evaluate_average_part(&self) -> Value {
        json!({
            "ensemble": self.ensemble,
            "agent": self.agent,
            "evaluation": self.evaluation,
        })
    }

    /// What an evaluation of the agent reads, beyond its controller.
    pub fn evaluate_part(&self) -> Value {
        json!({ "agent": self.agent, "evaluation": self.evaluation })
    }
}
