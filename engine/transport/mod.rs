//! Across processes and machines: the wire format and the zenoh adapters.
//!
//! [`wire`] encodes and decodes messages (MessagePack, openpi's ndarray layout); [`peer`] puts
//! the VLA and the robot behind the executor's traits over zenoh, publishes trace events and
//! listens for e-stops; [`openpi`] speaks openpi's websocket policy protocol; [`sim_peer`]
//! runs the simulator as zenoh peers; [`fleet`] watches every engine under a prefix.

pub mod fleet;
pub mod openpi;
pub mod peer;
pub mod sim_peer;
pub mod wire;
