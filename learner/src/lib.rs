//! `cusgail-learner`: trains the policy and everything around it with tch
//! (libtorch), on one or more devices.
//!
//! - [`nets`]: the Gaussian policy with CIL branches and an optional GRU over
//!   the history frames, the value network, the discriminators (binary and
//!   DC), InfoGAIL's posterior.
//! - [`losses`]: every loss and reward, one function each, with its equation.
//! - [`ppo`], [`discriminator`], [`bc`], [`posterior`] (InfoGAIL): one
//!   epoch of each update, on the shared skeleton of [`epoch`].
//! - [`parallel`]: data parallelism over devices; [`optim`]: Adam with
//!   clipping; [`normalizer`]: running observation statistics.
//! - [`flops`]: what one iteration costs in FLOPs (the bench's roofline).
//! - [`trainer`]: the learner's whole state, its adversarial update (whose
//!   two parts [`overlap`] runs side by side on a CPU), its weights export
//!   ([`export`]) and checkpoints ([`checkpoint`]).
//! - [`experiment`]: the TOML experiment config; [`handle`]: a running
//!   experiment as the control service steers it; [`run`]: the training
//!   loop of one experiment; [`service`]: the `Weights` and `Control` gRPC
//!   services; [`replay`]: the client of replay; [`validation`]: the
//!   validation that keeps a run's best policy, and the evaluation table on
//!   the test segment; [`tensorboard`]: event files.
//!
//! What this crate must not do: define wire formats (the weights manifest
//! is `cusgail_proto`'s `PolicyWeights`), or reach into the actors: they get
//! only the manifest.

#![forbid(unsafe_code)]

pub mod bc;
pub mod bench;
pub mod checkpoint;
pub mod discriminator;
pub mod epoch;
pub mod experiment;
pub mod export;
pub mod flops;
pub mod handle;
pub mod lockstep;
pub mod losses;
pub mod nets;
pub mod normalizer;
pub mod optim;
pub mod overlap;
pub mod parallel;
pub mod parallel_check;
pub mod posterior;
pub mod ppo;
pub mod replay;
pub mod run;
pub mod service;
pub mod shuffle;
pub mod tensorboard;
pub mod trainer;
pub mod validation;
