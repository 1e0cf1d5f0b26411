//! The simulator's errors: each says what was wrong and with which value.

use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum SimError {
    #[error("unknown town '{0}': expected Town01 or Town02")]
    UnknownTown(String),
    #[error("unknown weather '{0}': expected a CARLA preset id 0-14 or a name such as ClearNoon")]
    UnknownWeather(String),
    #[error("spawn point {index} is out of range: {town} has spawn points 0..{count}")]
    SpawnOutOfRange {
        town: String,
        index: usize,
        count: usize,
    },
    #[error("pose {index} is out of range: each task has poses 0..{count}")]
    PoseOutOfRange { index: usize, count: usize },
    #[error("no route from spawn point {start} to spawn point {goal} in {town}")]
    NoRoute {
        town: String,
        start: usize,
        goal: usize,
    },
    #[error(
        "action {field} is {value}: actions must be finite numbers (values outside [-1, 1] are clamped)"
    )]
    NonFiniteAction { field: &'static str, value: f32 },
    #[error("invalid camera size {width}x{height}: both sides must be between 8 and 4096 pixels")]
    BadCameraSize { width: usize, height: usize },
    #[error("{what} jitter must be in [0, 1), got {value}")]
    BadJitter { what: &'static str, value: f32 },
    #[error("the probability of {what} must be in [0, 1], got {value}")]
    BadProbability { what: &'static str, value: f32 },
    #[error("step() called before reset() or after the episode ended")]
    EpisodeNotRunning,
    #[error("unknown {kind} '{value}': expected one of {expected}")]
    UnknownName {
        kind: &'static str,
        value: String,
        expected: &'static str,
    },
}
