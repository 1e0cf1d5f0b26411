//! CMA-ES and the gRPC evolution service: the coordinator holds the search distribution and
//! streams candidate vectors to workers, which send back their fitness. It knows nothing about
//! what the vectors mean (driving or otherwise): it optimises any vector against any fitness.

pub mod best;
pub mod client;
pub mod cmaes;
pub mod objectives;

pub use cmaes::{
    CmaError, CmaEs, Direction, Options, RestartStrategy, Selection, StopCriteria, Termination,
};
pub use objectives::Objective;
pub mod service;
pub mod signal;
pub mod subspace;

pub use best::BestFile;
pub use service::{Coordinator, RunConfig, RunSummary, ServiceConfig};
