//! The coordinator service: a run (CMA-ES plus leases, validation, checkpoints), or a batch of
//! fixed tasks, served over gRPC.

pub mod auth;
pub mod bundle;
pub mod checkpoint;
pub mod config;
pub mod generation;
pub mod history;
mod http;
pub mod metrics;
mod page;
mod plot;
mod roster;
pub mod run;
pub mod search;
mod server;

pub use config::{RunConfig, ServerTls, ServiceConfig, Verification};
pub use roster::{Rate, Throughput, WorkerRow};
pub use search::{BatchConfig, BatchTask};
pub use server::{Coordinator, RunSummary};
