//! Who acts in an episode: the [`actor::Actor`] trait, the scripted experts and diagnostic
//! controllers with their motion primitives, and the learned policy as an actor.

pub mod actor;
pub mod audio_only;
pub mod blind;
pub mod expert;
pub mod policy_actor;
pub mod primitives;
