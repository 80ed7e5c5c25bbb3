//! Clients of the server. [`load`] is the load generator behind `recell
//! load`: many concurrent real-time sessions and what the server adds to
//! their latency.

pub mod load;
