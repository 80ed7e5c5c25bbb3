//! Clients of the server: [`stream`] sends one recording or live audio and
//! saves the poses (`recell stream`), [`load`] runs many real-time sessions
//! and measures what the server adds to their latency (`recell load`);
//! [`connection`] is what both share; `mic` (cargo feature `mic`) captures
//! the microphone for `recell stream --mic`.

pub mod connection;
pub mod load;
#[cfg(feature = "mic")]
pub mod mic;
pub mod stream;

/// The `q` quantile (nearest rank) of sorted values; `None` when empty.
pub fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len().max(1));
    sorted.get(rank - 1).copied()
}
