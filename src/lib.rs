//! recell: a real-time streaming gesture server. Speech goes in (PCM audio and,
//! when a client has them, transcript word spans); full-body poses on the
//! GENEA 2022 skeleton come out at 30 frames a second.
//!
//! This crate owns every data format of the system, so that the server and the
//! Python training side can never compute features differently: training calls
//! the `recell` binary (`recell features`, `recell dataset`) to turn data into
//! arrays. The compute modules (`audio`, `text`, `motion`) are synchronous and
//! pure; only `engine` (threads), `server` and `client` (sockets, clocks) are not.

pub mod array;
pub mod audio;
pub mod bench;
pub mod cli;
pub mod client;
pub mod dataset;
pub mod engine;
pub mod error;
pub mod features;
pub mod install;
pub mod model;
pub mod motion;
pub mod server;
pub mod stream;
pub mod text;
