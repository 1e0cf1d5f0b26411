//! The lab's instruments: tools for looking into a controller, which no result depends on.

pub mod trace;
