//! The embedded driving simulator.
