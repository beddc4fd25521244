//! π_exp once per weights stream (`CollisionAvoidance.expert_policy`).
//!
//! The collision-avoidance mechanism's expert policy is frozen for a whole
//! experiment, yet every published version names it: a Watch stream sends
//! it with its first message and leaves it out of the next ones while its
//! version stays the same ([`ExpertSent`]); the receiver puts the one it
//! kept back in ([`ExpertKept`]), so every message it hands on is whole.

use crate::cusgail::v1::PolicyWeights;

/// The sending end of one stream: which π_exp it has sent.
#[derive(Debug, Default)]
pub struct ExpertSent {
    version: Option<u64>,
}

impl ExpertSent {
    /// `weights` to send: π_exp left out if this stream already carried its version.
    pub fn thin(&mut self, weights: &PolicyWeights) -> PolicyWeights {
        let mut message = weights.clone();
        if let Some(settings) = &mut message.collision_avoidance {
            if self.version == Some(settings.expert_version) {
                settings.expert_policy = None;
            }
            self.version = Some(settings.expert_version);
        }
        message
    }
}

/// The receiving end of one stream: the π_exp it was last sent.
#[derive(Debug, Default)]
pub struct ExpertKept {
    expert: Option<Box<PolicyWeights>>,
}

impl ExpertKept {
    /// Puts π_exp back into `weights` where the sender left it out, and
    /// keeps the one a message carries; an error where the sender left out
    /// a version this stream never carried.
    pub fn restore(&mut self, weights: &mut PolicyWeights) -> Result<(), String> {
        let Some(settings) = &mut weights.collision_avoidance else {
            return Ok(());
        };
        match &settings.expert_policy {
            Some(expert) => self.expert = Some(expert.clone()),
            None => match &self.expert {
                Some(kept) if kept.version == settings.expert_version => settings.expert_policy = Some(kept.clone()),
                _ => {
                    return Err(format!(
                        "version {}: the collision-avoidance expert policy v{} was left out and this stream never \
                         carried it",
                        weights.version, settings.expert_version
                    ));
                }
            },
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cusgail::v1::CollisionAvoidance;

    fn weights(version: u64, expert_version: u64) -> PolicyWeights {
        let expert = PolicyWeights { version: expert_version, experiment: "π_exp".into(), ..Default::default() };
        PolicyWeights {
            version,
            collision_avoidance: Some(Box::new(CollisionAvoidance {
                expert_policy: Some(Box::new(expert)),
                expert_version,
                threshold: 32.0,
                ..Default::default()
            })),
            ..Default::default()
        }
    }

    #[test]
    fn a_stream_carries_the_expert_once_per_version_and_the_receiver_restores_it() {
        let (mut sent, mut kept) = (ExpertSent::default(), ExpertKept::default());
        let published = [weights(1, 7), weights(2, 7), weights(3, 7), weights(4, 8), weights(5, 8)];
        let carried: Vec<bool> = published
            .iter()
            .map(|w| {
                let mut message = sent.thin(w);
                let carries = message.collision_avoidance.as_ref().unwrap().expert_policy.is_some();
                kept.restore(&mut message).unwrap();
                assert_eq!(&message, w, "the receiver hands on the message as published");
                carries
            })
            .collect();
        assert_eq!(carried, [true, false, false, true, false]);
        // Weights without the mechanism pass through untouched.
        let plain = PolicyWeights { version: 6, ..Default::default() };
        let mut message = sent.thin(&plain);
        kept.restore(&mut message).unwrap();
        assert_eq!(message, plain);
    }

    #[test]
    fn an_expert_left_out_that_the_stream_never_carried_is_an_error() {
        let mut thinned = ExpertSent { version: Some(7) }.thin(&weights(2, 7));
        let error = ExpertKept::default().restore(&mut thinned).unwrap_err();
        assert!(error.contains("expert policy v7 was left out"), "{error}");
    }
}
