//! Clients of the server: [`stream`] sends one recording and saves the
//! poses (`recell stream`), [`load`] runs many real-time sessions and
//! measures what the server adds to their latency (`recell load`);
//! [`connection`] is what both share.

pub mod connection;
pub mod load;
pub mod stream;
