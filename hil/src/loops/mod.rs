//! The closed loops that run an episode: one engine ([`episode`]) with its direct and host-
//! controller settings, the realtime loop of separate processes, the done rule, and the thread pool
//! episodes run on.

pub mod episode;
pub mod episode_end;
pub mod host_loop;
pub mod parallel;
pub mod realtime;
pub mod realtime_trace;
