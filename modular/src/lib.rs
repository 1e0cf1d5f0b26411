//! The modular pipeline (MP) of the CARLA paper (Dosovitskiy et al., 2017, section 4.1): the
//! baseline that drives by rules on what its perception tells it, with nothing learned end to
//! end. Its stages, each a module:
//!
//! - [`birdseye`]: the camera's segmentation projected onto the ground, in the car's frame. The
//!   camera's mounting is known, so every ground cell has one pixel.
//! - [`lane`]: the lane ahead, estimated from the road's edges in that view: its centre is a
//!   quarter of the road's width in from the right edge, as our two-lane roads are drawn.
//!   Junctions show as openings in an edge.
//! - [`pilot`]: the planner and the controller. Pure pursuit on the estimated lane, a planned
//!   arc into the crossing road when the route's command says turn, a PI controller for
//!   speed, and a stop for whatever stands in the car's path.
//!
//! The perception itself is the caller's: the simulator's own segmentation ("MP with perfect
//! perception", the pipeline's upper bound) or a network's prediction of it.

pub mod birdseye;
pub mod lane;
pub mod pilot;

pub use birdseye::{BirdsEye, Projection};
pub use lane::LaneEstimate;
pub use pilot::{Pilot, PilotSettings};
