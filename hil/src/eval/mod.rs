//! Measuring episodes: the headline score, policy evaluation, the diagnostic tables, the audio
//! probe, mutual information, and the per-episode traces and pictures.

pub mod diagnose;
pub mod episode_plot;
pub mod episode_trace;
pub mod mutual_information;
pub mod policy_eval;
pub mod probe;
pub mod score;
