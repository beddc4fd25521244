//! `cusgail-policy`: what actors and the learner both run, without any
//! transport.
//!
//! - [`policy`]: batched pure-Rust inference of the policy network from the
//!   learner's `PolicyWeights` ([`Policy`]), and Gaussian action sampling.
//! - [`env`]: episodes on a data set's expert scenes, PS-GAIL style: N
//!   recorded vehicles handed to the policy, the rest to expert drivers.
//! - [`rollout`]: E envs stepped with one batched forward pass, and the
//!   chunks of their samples with each agent's segment contiguous.
//! - [`avoidance`]: the collision-avoidance mechanism: a BC expert policy
//!   beside the generator, and a k-d tree of expert states whose actions
//!   replace the generator's where the two policies disagree.
//! - [`evaluate`]: the micro and macro metrics of a policy per agent count,
//!   beside the oracle row of the expert data.
//!
//! Actors (`cusgail-actor`) step rollouts and send their chunks to replay;
//! the learner evaluates and validates its policies with the same code, and
//! checks this inference against libtorch.
//!
//! What this crate must not do: link libtorch or any other tensor runtime,
//! talk to any process (no gRPC, no shared memory), or interpret
//! observations beyond the indicator flags a terminal step sets.

// Not `forbid(unsafe_code)`: the matrix products call the `gemm` crate's
// raw-pointer kernel (policy.rs, with its SAFETY argument).

pub mod avoidance;
pub mod env;
pub mod evaluate;
pub mod policy;
pub mod realism;
pub mod rollout;
#[cfg(any(test, feature = "test-fixtures"))]
pub mod testing;

pub use policy::{Policy, PolicyError, PolicyInput, PolicyOutput, Scratch};
