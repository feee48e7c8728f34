//! The integration tests, as one crate: each module is one area, and the crate links against
//! the library (zenoh, candle, ...) once instead of once per file.
//!
//! Layout: `common` has the helpers for tests that run real processes (peers killed when
//! dropped, free loopback ports, bounded waits); snapshots are under `snapshots/`, named
//! `it__<module>__<test>.snap`; data files the tests read are beside this directory
//! (`tests/invalid/`, `tests/invalid-scenarios/`, `tests/tasks/`, `tests/wire/`,
//! `tests/analyze/`). Paths are relative to the package root, where `cargo test` runs them.

mod common;

mod acl;
mod aloha;
mod analyze;
mod architecture;
mod browser;
mod build;
mod cli;
mod detector;
mod diagnostics;
mod docs;
mod evidence;
mod executor;
mod faults;
mod fleet;
mod flow;
mod head;
mod large;
mod layers;
mod openpi;
mod operator;
mod parallel;
mod pipelined;
mod plot;
mod properties;
mod record;
mod resume;
mod scenario;
mod schema;
mod sweep;
mod traces;
mod wire;
mod zenoh;
