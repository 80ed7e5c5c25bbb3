//! Clients of the server: [`stream`] sends one recording and saves the
//! poses (`recell stream`), [`load`] runs many real-time sessions and
//! measures what the server adds to their latency (`recell load`);
//! [`connection`] is what both share.

pub mod connection;
pub mod load;
pub mod stream;

/// The `q` quantile (nearest rank) of sorted values; `None` when empty.
pub fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len().max(1));
    sorted.get(rank - 1).copied()
}
