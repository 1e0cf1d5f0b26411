//! The top floor, where driving meets the network. Its rooms:
//!
//! - [`driving`]: the driving worker, what a worker process computes for a coordinator: the
//!   training fitness, the typed objectives, lockstep rollouts with the frozen V + M.
//! - [`controller`]: the evolved controllers' files, and an ensemble's average.
//! - [`evaluate`] and [`validation`]: scoring an agent, on the CoRL2017 benchmark with the
//!   paper's tables (locally or spread over workers), and in Town01's validation copies.
//! - [`subspace`]: the principal directions of C's inputs that C may be searched in.
//! - [`lab`]: instruments for looking into a controller (step-by-step traces).
//! - [`experiment`] and [`pipeline`]: an experiment as data, and the one-process run of it.

pub mod cli;
pub mod controller;
pub mod driving;
pub mod evaluate;
pub mod experiment;
pub mod lab;
pub mod pipeline;
pub mod subspace;
pub mod validation;

pub use driving::fitness::DrivingConfig;
pub use driving::rollout::EpisodePlan;
pub use driving::worker::DrivingEvaluator;
