//! The learned side of the driving agent: World Models' V (the VAE), M (the LSTM memory) and C
//! (the linear controller) of paper Algorithm 1, steps 1 to 3 and the controller of step 4.
//! The crate covers the driving data they learn from, their training, and the frozen, hashed form
//! (`Bundle`, `Policy`, `BatchedPolicy`) that workers drive with. See README.md for the formats.

pub mod bundle;
pub mod collect;
pub mod config;
pub mod controller;
pub mod conv;
pub mod dataset;
pub mod encode;
pub mod fast;
pub mod imitate;
pub mod memory;
pub mod npy;
pub mod optim;
pub mod params;
pub mod picture;
pub mod policy;
pub mod progress;
pub mod score;
pub mod train_memory;
pub mod train_vae;
pub mod vae;

pub use bundle::Bundle;
pub use config::{MemoryConfig, VaeConfig};
pub use controller::{Action, Controller};
pub use memory::Memory;
pub use policy::{BatchedPolicy, Policy};
pub use vae::Vae;
