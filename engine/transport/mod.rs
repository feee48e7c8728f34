//! Across processes and machines: the wire format and the zenoh adapters.
//!
//! [`wire`] encodes and decodes messages (MessagePack, openpi's ndarray layout); [`peer`] puts
//! the VLA and the robot behind the executor's traits over zenoh, publishes trace events and
//! listens for e-stops; [`serve`] runs the simulator as zenoh peers.

pub mod openpi;
pub mod peer;
pub mod sim_peer;
pub mod wire;
