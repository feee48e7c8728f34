//! seqrun runs long-horizon robot manipulation tasks declared in YAML.
//!
//! A task file ([`spec`]) compiles into a stage graph ([`compile`]); the executor ([`exec`])
//! walks it, asking a Vision-Language-Action model for an action chunk and a completion
//! probability `p` at every step, and moves to the next stage when `p` falls below the stage's
//! threshold. The built-in simulator ([`sim`]) stands in for the robot and the model; every run
//! writes a JSON Lines trace ([`trace`]). [`cli`] is the `seqrun` command.
//!
//! See ARCHITECTURE.md for the flow and the invariants of each module.

// Each module's `//!` layout names its private submodules for whoever reads the code;
// `cargo doc --document-private-items` renders those links.
#![allow(rustdoc::private_intra_doc_links)]

pub mod analysis;
pub mod cli;
pub mod compile;
pub mod console;
pub mod dataset;
pub mod exec;
pub mod scenario;
pub mod signal;
pub mod sim;
pub mod spec;
pub mod stats;
pub mod study;
pub mod trace;
pub mod transport;
