//! The embedded driving simulator: towns, vehicle, camera, weather, CoRL2017 episodes and the
//! expert driver, so that nobody needs CARLA to train or test the project.
//!
//! ```no_run
//! use sim::{Action, Env, EnvConfig, EpisodeSpec, Expert, NoiseConfig};
//! let mut env = Env::new(EnvConfig::default()).unwrap();
//! let (start, goal) = sim::benchmark::poses(sim::TownId::Town01, sim::Task::Straight)[0];
//! env.reset(EpisodeSpec { start, goal, traffic: Default::default() }, 7).unwrap();
//! let mut expert = Expert::new(NoiseConfig::OFF, 7);
//! while !env.done() {
//!     let action = expert.act(&env).applied;
//!     let step = env.step(action).unwrap();
//!     let _frame = env.frame(); // 128x128 RGB, the observation
//!     let _ = step.reward;
//! }
//! assert!(env.summary().unwrap().success);
//! ```

pub mod benchmark;
pub mod camera;
pub mod command;
pub mod env;
pub mod error;
pub mod expert;
pub mod geom;
pub mod infraction;
pub mod measure;
pub mod picture;
pub mod render;
pub mod reward;
pub mod town;
pub mod traffic;
pub mod vehicle;
pub mod weather;

pub use benchmark::{Condition, Task};
pub use camera::{CameraConfig, Frame, SegClass, SegFrame};
pub use command::Command;
pub use env::{Env, EnvConfig, EpisodeSpec, EpisodeSummary, Outcome, StepResult};
pub use error::SimError;
pub use expert::{Expert, ExpertAction, NoiseConfig};
pub use measure::Measurements;
pub use render::{ActorBox, Renderer};
pub use reward::RewardConfig;
pub use town::{Town, TownId};
pub use vehicle::{Action, DT};
pub use weather::Weather;
