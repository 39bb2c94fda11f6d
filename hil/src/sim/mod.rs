//! The simulated world: the robot, the room's acoustics, the depth camera, the containers, and the
//! two tasks (pouring by ear; closing a cabinet until the latch clicks), stepped by
//! [`world::World`].

pub mod acoustics;
pub mod audio_features;
pub mod cabinet;
pub mod camera;
pub mod container;
pub mod pose;
pub mod pouring;
pub mod rng;
pub mod robot;
pub mod task;
pub mod world;
