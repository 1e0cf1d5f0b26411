//! The run's sizes and counts: the `quick`, `paper` and `tiny` presets, each default with the
//! measurement that chose it, and what the evolution's episodes are made of.

use crate::fitness::{DrivingConfig, Routes};
use anyhow::{Result, bail};
use model::train_vae::VaeTarget;
use model::{Bundle, Exposure};
use serde::{Deserialize, Serialize};
use sim::benchmark::Task;

/// Every size and count of a run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Preset {
    pub name: String,
    pub image_size: usize,
    pub latent: usize,
    pub channels: [usize; 4],
    pub hidden: usize,
    /// Simulated hours of expert driving (10 frames a second).
    pub data_hours: f64,
    pub vae_epochs: usize,
    pub vae_batch: usize,
    /// V's colour jitter (`VaeTrainOptions::colour_jitter`).
    #[serde(default)]
    pub vae_colour_jitter: f32,
    /// What V's decoder draws (`VaeTrainOptions::target`): the frame, or its segmentation.
    #[serde(default)]
    pub vae_target: VaeTarget,
    /// How V sets each frame's brightness (`model::Exposure`): as recorded, or a gain per
    /// frame that brings the ground ahead to one mean brightness.
    #[serde(default)]
    pub vae_exposure: Exposure,
    pub memory_epochs: usize,
    pub memory_seq: usize,
    pub population: usize,
    pub generations: u64,
    pub episodes_per_candidate: usize,
    /// Initial step size. Small, because z and h feed 3 outputs through tanh and sigmoids: with
    /// 0.1 the first controllers steer gently instead of banging from lock to lock.
    pub sigma0: f64,
    /// The paper's "best 20%" parents instead of CMA-ES's standard log weights on the best half.
    pub paper_selection: bool,
    /// Separable CMA-ES (a diagonal covariance): faster to adapt when the generations are few
    /// for the dimension.
    #[serde(default)]
    pub separable: bool,
    /// Evolutions of C on the same bundle, member k with seed `seed + 1000 k`; the controller
    /// evaluated is the average of their final means (`crate::controller`). 1: one evolution.
    #[serde(default = "one")]
    pub ensemble: usize,
    /// With an ensemble: average only the N members that drove Town01's validation copies
    /// best (`crate::validation`), never looking at the benchmark. None: all of them.
    #[serde(default)]
    pub select_members: Option<usize>,
    /// Copies of the validation town driven in weathers that neither training nor the
    /// benchmark uses (`ValidationOptions::other_weather_copies`), beside the 4 in the
    /// training weathers; the members are then ranked on both alike.
    #[serde(default)]
    pub validation_other_weather_copies: u32,
    pub max_steps: Option<u32>,
    /// C sees z drawn from V's posterior while it evolves (`DrivingConfig::sample_z`).
    #[serde(default)]
    pub sample_z: bool,
    /// The fitness's lane term (`RewardConfig::lane`): 0 is eq. 1 alone.
    #[serde(default)]
    pub lane_penalty: f32,
    /// The fitness's speed limit in km/h (`RewardConfig::speed_limit_kmh`): None is eq. 1 alone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speed_limit_kmh: Option<f32>,
    /// A speed governor between C and the car in km/h (`DrivingConfig::governor_kmh`), in the
    /// evolution, the validation and the evaluation alike: part of the agent. None: the paper's C.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speed_governor_kmh: Option<f32>,
    /// The fitness's weight decay (`DrivingConfig::weight_decay`): 0 is eq. 1 alone.
    #[serde(default)]
    pub weight_decay: f32,
    /// Which routes the training episodes start from (`DrivingConfig::routes`).
    #[serde(default)]
    pub routes: Routes,
    /// The camera's height jitter per episode in the training data and the evolution
    /// (`sim::EnvConfig::camera_height_jitter`); the benchmark keeps the camera where it is.
    #[serde(default)]
    pub camera_height_jitter: f32,
    /// The material jitter of the training data (`sim::EnvConfig::material_jitter`): V learns
    /// the town's segmentation in other materials' colours.
    #[serde(default)]
    pub material_jitter: f32,
    /// The probability that an episode of the training data paints each kind of lane marking
    /// yellow (`sim::EnvConfig::yellow_markings`): V learns lines in either paint.
    #[serde(default)]
    pub yellow_markings: f32,
    /// How far, at most, each episode of the training data draws the pavement's colour towards
    /// the asphalt's (`sim::EnvConfig::pavement_blend`): V learns to find the kerb where the
    /// pavement is barely brighter than the road. Written to preset.json only when on.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub pavement_blend: f32,
    /// Restyled copies of Town01 that the training data also drives in
    /// (`CollectOptions::town_variants`): V learns roads of other widths and markings.
    #[serde(default)]
    pub town_variants: u32,
    /// Restyled copies of Town01 that the evolution's episodes also drive in
    /// (`DrivingConfig::town_variants`); the benchmark keeps the towns as they are.
    #[serde(default)]
    pub evolve_town_variants: u32,
    /// The material jitter of the evolution's episodes (`DrivingConfig::material_jitter`): C
    /// drives on surfaces in colours of their own; the benchmark keeps the towns' own.
    #[serde(default)]
    pub evolve_material_jitter: f32,
    /// The pavement blend of the evolution's episodes (`DrivingConfig::pavement_blend`): C is
    /// chosen on faint kerbs too; the benchmark keeps the towns' own. Written to preset.json
    /// only when on.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub evolve_pavement_blend: f32,
    /// The steering disturbance of the evolution's episodes (`DrivingConfig::steer_noise`): C
    /// learns to bring the car back to its lane; the benchmark never disturbs it.
    #[serde(default)]
    pub evolve_steer_noise: f32,
    /// What C reads: the paper's `[z, h]`, or z alone.
    #[serde(default)]
    pub controller_inputs: ControllerInputs,
    /// Search C only in the span of the top K principal directions of its inputs in Town01,
    /// per output (`crate::subspace`): 3 K + 3 numbers instead of 3 (latent + hidden) + 3.
    #[serde(default)]
    pub controller_subspace: Option<usize>,
    /// With `controller_subspace`: leave out of it the directions along which the inputs' mean
    /// differs between the training data's weathers (`crate::subspace`, "Blind to the training
    /// weathers"), so that C answers every training weather's mean input alike.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub subspace_weather_blind: bool,
    /// Local workers during evolution (one thread each).
    pub workers: usize,
    pub eval_tasks: Vec<Task>,
    pub seed: u64,
}

fn one() -> usize {
    1
}

fn is_zero(v: &f32) -> bool {
    *v == 0.0
}

/// What C reads ([`model::controller`]'s two layouts).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControllerInputs {
    /// The paper's eq. 5: `W [z_t, h_{t-1}] + b`.
    #[default]
    ZAndH,
    /// `W z_t + b`, the World Models ablation's "V model only": no parameter reads M's state,
    /// which the new town can drive where Town01 never took it.
    Z,
}

impl std::str::FromStr for ControllerInputs {
    type Err = String;

    fn from_str(s: &str) -> Result<ControllerInputs, String> {
        match s {
            "zh" => Ok(ControllerInputs::ZAndH),
            "z" => Ok(ControllerInputs::Z),
            _ => Err(format!(
                "controller inputs '{s}' are neither 'zh' (z and M's state) nor 'z' (z alone)"
            )),
        }
    }
}

impl Preset {
    /// The paper's sizes and method with none of our levers on: 128x128 frames, z = 128, LSTM
    /// 256, 5 hours of data, the paper's VAE drawing the frame, full CMA-ES with its "best 20%"
    /// parents, episodes never capped. Every preset starts here and names what it changes, so
    /// that a lever one preset turns on stays off in the others.
    fn base() -> Preset {
        Preset {
            name: String::new(),
            image_size: 128,
            latent: 128,
            channels: [32, 64, 128, 256],
            hidden: 256,
            data_hours: 5.0,
            vae_epochs: 10,
            vae_batch: 32,
            vae_colour_jitter: 0.0,
            vae_target: VaeTarget::Frame,
            vae_exposure: Exposure::Fixed,
            memory_epochs: 20,
            memory_seq: 100,
            population: 64,
            generations: 300,
            episodes_per_candidate: 8,
            sigma0: 0.1,
            paper_selection: true,
            separable: false,
            ensemble: 1,
            select_members: None,
            validation_other_weather_copies: 0,
            max_steps: None,
            sample_z: false,
            lane_penalty: 0.0,
            speed_limit_kmh: None,
            speed_governor_kmh: None,
            weight_decay: 0.0,
            routes: Routes::Benchmark,
            camera_height_jitter: 0.0,
            material_jitter: 0.0,
            yellow_markings: 0.0,
            pavement_blend: 0.0,
            town_variants: 0,
            evolve_town_variants: 0,
            evolve_material_jitter: 0.0,
            evolve_pavement_blend: 0.0,
            evolve_steer_noise: 0.0,
            controller_inputs: ControllerInputs::ZAndH,
            controller_subspace: None,
            subspace_weather_blind: false,
            workers: 2,
            eval_tasks: vec![Task::Straight],
            seed: 1,
        }
    }

    /// About 8 to 13 minutes on 2 quiet cores, depending on the machine: 64x64 frames, a narrow
    /// V, small M, a short evolution.
    pub fn quick() -> Preset {
        Preset {
            name: "quick".into(),
            image_size: 64,
            latent: 32,
            channels: [16, 32, 64, 128],
            hidden: 64,
            data_hours: 0.5,
            vae_epochs: 4,
            // V draws the segmentation of what it sees, with buildings and sky as background,
            // from frames whose channels are scaled by gains in [0.5, 1.5]. Straight success
            // over seeds 1-5: 95.6/55.6/94.4/56.8 %, against 90.4/54.6/89.2/53.6 % with the whole
            // segmentation; over seeds 1-3 (lambda 16) the jitter lifted new town & weather
            // from 17 to 44 % and drawing the frame instead gave 76/25/81/5 %.
            vae_colour_jitter: 0.5,
            vae_target: VaeTarget::Road,
            memory_epochs: 10,
            memory_seq: 50,
            // The fitness is noisy (one generation's mean return swings by tens of points
            // between episode seeds); twice the population averages more of it out of each
            // update. Seeds 1-5: 90/55/89/54 % against 85/45/85/46 % with lambda 16.
            population: 32,
            generations: 100,
            episodes_per_candidate: 6,
            paper_selection: false,
            // 291 parameters and 1,600 evaluations: full CMA-ES barely adapts its covariance
            // in that budget (c_mu ~ 1e-4), the diagonal one does. Measured on the same bundle
            // and seeds: Straight success 82/31/82/22% against 75/9/64/2% with the full one.
            separable: true,
            max_steps: Some(300),
            // Evolutions from different seeds end nearly orthogonal (cosines 0.09-0.20 on seed
            // 3's bundle): most of each controller is drift along directions Town01 never
            // tests, which steer at random in Town02. The decay pulls them to zero. Seeds 1-5:
            // 98.6/61.8/98.8/70.0 % against 95.6/55.6/94.4/56.8 % without.
            weight_decay: 1.0,
            // Town02 at sunset is dark, and its asphalt and red paving differ by a third of
            // the brightness Town01's do: V trained on Town01's own materials loses the kerb
            // there (seed 1: 0 of 50 sunset episodes in Town02, 69 of 75 at noon). Surfaces
            // drawn with gains of their own teach V the kerb in any contrast. The README's
            // results table has the seeds.
            material_jitter: 0.5,
            ..Preset::base()
        }
    }

    /// The paper's sizes: 128x128 frames, z = 128, LSTM 256, 5 hours of data, 1155 controller
    /// parameters. Days of CPU time, not minutes.
    pub fn paper() -> Preset {
        Preset {
            name: "paper".into(),
            // The whole segmentation, not the quick preset's road one: at these sizes, scaled
            // to 15 minutes of data, 3 V epochs and 40 generations of lambda 32, Straight
            // success was 81/53/64/18 % with it against 73/24/74/22 % with the road target
            // (one run each), and with lambda 16 78/54/40/34 % against 38/4/32/2 % with the
            // paper's V drawing the frame (`--vae-target frame --vae-colour-jitter 0`).
            vae_colour_jitter: 0.5,
            vae_target: VaeTarget::Segmentation,
            // The quick preset's weight decay, scaled as in the README (15 minutes of data, 3 V
            // epochs, 40 generations of lambda 16): 84/73/68/48 % with evolution seed 1, but
            // 90/34/58/4 % with seed 1001, so it is not on.
            weight_decay: 0.0,
            // The quick preset's material jitter, on a V trained 8 epochs on 15 minutes of
            // data, lambda 64 x 10 generations of 4 episodes: seeds 1 and 1001 drove
            // 86/80/84/84 and 98/58/100/50 % against 92/68/88/70 and 84/56/86/42 % without,
            // and the two averaged 96/76/92/82 % against 89/59/86/60 %.
            material_jitter: 0.5,
            ..Preset::base()
        }
    }

    /// A smoke test of every stage in a minute or two: tiny models, a few generations.
    pub fn tiny() -> Preset {
        Preset {
            name: "tiny".into(),
            channels: [8, 16, 32, 64],
            latent: 16,
            hidden: 32,
            data_hours: 0.02,
            vae_epochs: 1,
            memory_epochs: 2,
            memory_seq: 20,
            population: 8,
            generations: 3,
            episodes_per_candidate: 2,
            max_steps: Some(100),
            ..Preset::quick()
        }
    }

    pub fn named(name: &str) -> Result<Preset> {
        match name {
            "quick" => Ok(Preset::quick()),
            "paper" => Ok(Preset::paper()),
            "tiny" => Ok(Preset::tiny()),
            _ => bail!("unknown preset '{name}': expected quick, paper or tiny"),
        }
    }

    /// The length of the vectors the evolution searches for `bundle`.
    pub fn controller_dimension(&self, bundle: &Bundle) -> usize {
        match self.controller_inputs {
            ControllerInputs::ZAndH => bundle.controller_params(),
            ControllerInputs::Z => bundle.z_only_controller_params(),
        }
    }

    pub fn driving(&self) -> DrivingConfig {
        DrivingConfig {
            max_steps: self.max_steps,
            sample_z: self.sample_z,
            reward: sim::RewardConfig {
                lane: self.lane_penalty,
                speed_limit_kmh: self.speed_limit_kmh,
                ..sim::RewardConfig::default()
            },
            camera_height_jitter: self.camera_height_jitter,
            weight_decay: self.weight_decay,
            routes: self.routes,
            material_jitter: self.evolve_material_jitter,
            pavement_blend: self.evolve_pavement_blend,
            town_variants: self.evolve_town_variants,
            steer_noise: self.evolve_steer_noise,
            governor_kmh: self.speed_governor_kmh,
            ..DrivingConfig::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pavement_blend_is_written_only_when_on_and_read_back() {
        let plain = serde_json::to_value(Preset::paper()).unwrap();
        assert!(plain.get("pavement_blend").is_none(), "{plain}");
        let back: Preset = serde_json::from_value(plain).unwrap();
        assert_eq!(back.pavement_blend, 0.0);
        let blended = Preset {
            pavement_blend: 0.9,
            ..Preset::paper()
        };
        let json = serde_json::to_value(&blended).unwrap();
        assert_eq!(json["pavement_blend"], serde_json::json!(0.9f32));
        assert!(json.get("evolve_pavement_blend").is_none(), "{json}");
        let back: Preset = serde_json::from_value(json).unwrap();
        assert_eq!(back.pavement_blend, 0.9);
        let evolved = Preset {
            evolve_pavement_blend: 0.9,
            ..Preset::paper()
        };
        let json = serde_json::to_value(&evolved).unwrap();
        let back: Preset = serde_json::from_value(json).unwrap();
        assert_eq!(back.driving().pavement_blend, 0.9);
        assert!(back.driving().objective().ends_with(",pavement=0.9"));
    }

    #[test]
    fn a_speed_limit_and_a_governor_are_written_only_when_set_and_reach_the_objective() {
        let plain = serde_json::to_value(Preset::paper()).unwrap();
        assert!(plain.get("speed_limit_kmh").is_none(), "{plain}");
        assert!(plain.get("speed_governor_kmh").is_none(), "{plain}");
        assert!(
            !Preset::paper()
                .driving()
                .objective()
                .contains("speed_limit")
        );
        let limited = Preset {
            speed_limit_kmh: Some(30.0),
            speed_governor_kmh: Some(35.0),
            max_steps: Some(600),
            ..Preset::paper()
        };
        let json = serde_json::to_value(&limited).unwrap();
        let back: Preset = serde_json::from_value(json).unwrap();
        assert_eq!(back, limited);
        let objective = back.driving().objective();
        assert!(objective.contains(",speed_limit=30"), "{objective}");
        let read = DrivingConfig::from_objective(&objective).unwrap();
        assert_eq!(read.reward.speed_limit_kmh, Some(30.0));
        assert!(objective.ends_with(",governor=35"), "{objective}");
        assert_eq!(read.governor_kmh, Some(35.0));
    }
}
