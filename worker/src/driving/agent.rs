//! Who drives an episode: C on the frozen V + M, or a baseline that is not a controller of
//! the bundle. The rollouts, the benchmark's evaluation, the validation towns and the GIFs all
//! drive through an [`Agent`], so every approach is scored by the same harness.

use anyhow::{Result, ensure};
use model::train_vae::VaeTarget;
use model::{BatchedPolicy, Bundle, Vae};
use modular::{Pilot, PilotSettings};
use sim::{Action, CameraConfig, Env, SegFrame};
use std::sync::Arc;

/// An approach that can drive the benchmark's episodes.
#[derive(Clone)]
pub enum Agent {
    /// C on the frozen V + M: an evolved `best.json`, an ensemble's average, or a controller
    /// fitted to the expert (`model imitate`).
    Controller {
        bundle: Arc<Bundle>,
        params: Vec<f32>,
    },
    /// The modular pipeline ([`modular`]) with perfect perception: it reads the simulator's own
    /// segmentation, the pipeline's upper bound.
    Modular(PilotSettings),
    /// The modular pipeline on what V draws from the camera frame, read back as classes
    /// ([`model::score::drawn_classes`]): its perception learned. V must have been trained to
    /// draw a segmentation, `target`.
    ModularOnV {
        vae: Arc<Vae>,
        target: VaeTarget,
        settings: PilotSettings,
    },
}

/// The approach name of the modular pipeline on the simulator's segmentation.
pub const MP_PERFECT: &str = "MP (perfect perception)";
/// The approach name of the modular pipeline on V's drawing of the segmentation.
pub const MP: &str = "MP";

/// The modular pipeline's camera: CARLA's mounting at 128x128, the paper's frame size.
const MODULAR_SIDE: usize = 128;

impl Agent {
    /// The camera its episodes need, and whether they must render the segmentation too.
    pub fn camera(&self) -> (CameraConfig, bool) {
        match self {
            Agent::Controller { bundle, .. } => {
                let side = bundle.image_size();
                (CameraConfig::sized(side, side), false)
            }
            Agent::Modular(_) => (CameraConfig::sized(MODULAR_SIDE, MODULAR_SIDE), true),
            Agent::ModularOnV { vae, .. } => {
                let side = vae.config.image_size;
                (CameraConfig::sized(side, side), false)
            }
        }
    }

    /// The approach it is reported as, where the agent itself says (a controller's is its
    /// file's).
    pub fn approach(&self) -> Option<&'static str> {
        match self {
            Agent::Controller { .. } => None,
            Agent::Modular(_) => Some(MP_PERFECT),
            Agent::ModularOnV { .. } => Some(MP),
        }
    }

    /// Drivers for `n` episodes driven in lockstep.
    pub(crate) fn crew(&self, n: usize) -> Result<Crew> {
        Ok(match self {
            Agent::Controller { bundle, params } => {
                let per: Vec<&[f32]> = (0..n).map(|_| params.as_slice()).collect();
                Crew::Policy(BatchedPolicy::new(bundle.clone(), &per)?)
            }
            Agent::Modular(settings) => {
                let (camera, _) = self.camera();
                Crew::Pilots(vec![Pilot::new(*settings, &camera); n])
            }
            Agent::ModularOnV {
                vae,
                target,
                settings,
            } => {
                let (camera, _) = self.camera();
                Crew::PilotsOnV {
                    pilots: vec![Pilot::new(*settings, &camera); n],
                    vae: vae.clone(),
                    target: *target,
                }
            }
        })
    }
}

/// The drivers of one lockstep batch, one per episode.
pub(crate) enum Crew {
    /// One batched V call per step for all of them.
    Policy(BatchedPolicy),
    Pilots(Vec<Pilot>),
    /// Pilots that see what V draws, one batched V call (encode, then decode z's mean) per
    /// step for all of them.
    PilotsOnV {
        pilots: Vec<Pilot>,
        vae: Arc<Vae>,
        target: VaeTarget,
    },
}

impl Crew {
    /// The actions of the episodes whose `live` is set, from what each one's car sees and
    /// measures now.
    pub(crate) fn act(&mut self, envs: &[Env], live: &[bool]) -> Result<Vec<Option<Action>>> {
        match self {
            Crew::Policy(policy) => {
                for (i, env) in envs.iter().enumerate() {
                    if let Some(m) = env.measurements() {
                        policy.set_command(i, m.command);
                    }
                }
                let frames: Vec<_> = envs
                    .iter()
                    .zip(live)
                    .map(|(e, &l)| l.then(|| e.frame()))
                    .collect();
                Ok(policy
                    .step_frames(&frames)?
                    .into_iter()
                    .map(|a| a.map(Action::from))
                    .collect())
            }
            Crew::Pilots(pilots) => {
                ensure!(pilots.len() == envs.len(), "a pilot for every episode");
                pilots
                    .iter_mut()
                    .zip(envs)
                    .zip(live)
                    .map(|((p, env), &l)| {
                        if !l {
                            return Ok(None);
                        }
                        let (Some(seg), Some(m)) = (env.segmentation(), env.measurements()) else {
                            anyhow::bail!("the modular pipeline drives an episode that renders no segmentation");
                        };
                        Ok(Some(p.act(seg, m)))
                    })
                    .collect()
            }
            Crew::PilotsOnV {
                pilots,
                vae,
                target,
            } => {
                ensure!(pilots.len() == envs.len(), "a pilot for every episode");
                let at: Vec<usize> = (0..envs.len()).filter(|&i| live[i]).collect();
                let frames: Vec<&[u8]> =
                    at.iter().map(|&i| envs[i].frame().rgb.as_slice()).collect();
                let mut out = vec![None; envs.len()];
                if frames.is_empty() {
                    return Ok(out);
                }
                let (mu, _) = vae.encode(&model::vae::inputs_to_tensor(&frames, &vae.config)?)?;
                let drawn: Vec<f32> = vae.decode(&mu)?.flatten_all()?.to_vec1()?;
                let side = vae.config.image_size;
                for (k, &i) in at.iter().enumerate() {
                    let px = &drawn[k * side * side * 3..(k + 1) * side * side * 3];
                    let seg = SegFrame {
                        width: side,
                        height: side,
                        classes: model::score::drawn_classes(px, *target)?,
                    };
                    let m = envs[i]
                        .measurements()
                        .expect("a live episode has measurements");
                    out[i] = Some(pilots[i].act(&seg, m));
                }
                Ok(out)
            }
        }
    }
}
