//! Driving workers: the driving fitness, lockstep rollouts with the frozen V + M, the worker side
//! of the evolution service, the evolved controllers' files, the CoRL2017 evaluation with the
//! paper's tables, a validation town for choosing among evolutions, and the one-process
//! pipeline that runs the whole paper.

pub mod cli;
pub mod controller;
pub mod evaluate;
pub mod evaluator;
pub mod experiment;
pub mod fitness;
pub mod objective;
pub mod pipeline;
pub mod rollout;
pub mod subspace;
pub mod trace;
pub mod validation;

pub use evaluator::DrivingEvaluator;
pub use fitness::{DrivingConfig, EpisodePlan};
