//! Table IV's samples: the fused embedding z_t along a policy's own held-out rollouts, paired
//! with the rollout's outcome y (pouring: the poured volume in mL; cabinet: S).
//!
//! Each rollout runs through the direct loop with its steps recorded; the steps are then fed
//! again through a fresh [`PolicyActor`] so that z_t at every control step (10 Hz) comes
//! from exactly the observation the policy acted on at that step.

use avp_models::policy::Policy;

use crate::actors::policy_actor::{replay_observations, PolicySettings};
use crate::error::HilError;
use crate::eval::policy_eval::{model_error, run_policy_episode};
use crate::eval::score::Verdict;
use crate::loops::episode::{Ending, StepRecord};
use crate::sim::task::Outcome;
use crate::sim::world::EpisodeSpec;

/// The outcome Table IV relates z_t to.
pub fn outcome_of(verdict: &Verdict) -> f64 {
    match verdict.outcome {
        Outcome::Pour(p) => p.poured_m3 * 1e6,
        Outcome::Cabinet(c) => c.score,
    }
}

/// z_t at every step of one held-out rollout, and its outcome.
pub fn rollout(
    policy: &Policy,
    spec: EpisodeSpec,
    settings: PolicySettings,
    ending: Ending,
) -> Result<(Vec<Vec<f64>>, f64), HilError> {
    let episode = run_policy_episode(policy, spec, settings, ending, true).map_err(model_error)?;
    let z = latents(policy, settings, &episode.steps)?;
    Ok((z, outcome_of(&episode.verdict)))
}

/// The embedding after each recorded step.
fn latents(
    policy: &Policy,
    settings: PolicySettings,
    steps: &[StepRecord],
) -> Result<Vec<Vec<f64>>, HilError> {
    replay_observations(policy, settings, steps)
        .map_err(model_error)?
        .iter()
        .map(|obs| {
            let z = policy.latent(obs).map_err(model_error)?;
            Ok(z.into_iter().map(f64::from).collect())
        })
        .collect()
}
