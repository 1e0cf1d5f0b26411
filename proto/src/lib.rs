//! The gRPC contract between the CMA-ES coordinator and its workers: the generated messages and
//! clients/servers of `proto/evolution.proto`, plus the protocol version both sides check.

/// Generated code for package `evolution.v1`.
pub mod evolution {
    tonic::include_proto!("evolution.v1");
}

pub use evolution::*;

/// Bumped when a change breaks older peers; the coordinator refuses workers of another version.
pub const PROTOCOL_VERSION: u32 = 1;
