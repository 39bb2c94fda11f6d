//! Demonstration datasets: collection with noise injection into DP3 replay buffers, and drawing a
//! stored episode.

pub mod collect;
pub mod injection;
pub mod render;
