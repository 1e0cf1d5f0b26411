//! The driving worker: what a `worker run` process computes for a coordinator. A run's
//! objective ([`objective`]) names its episodes, the training ones of [`fitness`] or the
//! benchmark's; [`rollout`] drives them in lockstep with the frozen V + M (or any other
//! [`agent`]), and [`worker`] is the worker's side of the protocol.

pub mod agent;
pub mod fitness;
pub mod objective;
pub mod rollout;
pub mod worker;
