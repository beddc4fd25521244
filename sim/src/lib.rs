//! `cusgail-sim`: the deterministic traffic microsimulation of Cusgail.
//!
//! A [`scenario::Scenario`] (TOML) describes a road and its demand; a
//! [`traffic::Simulation`] steps it at 10 Hz with expert drivers
//! ([`driver`]); [`observation`] turns the scene into the fixed, named feature
//! vector the policy sees; [`kinematics`] derives (acceleration, yaw rate)
//! actions from any trajectory; [`metrics`] is the one implementation of the
//! papers' micro and macro metrics; [`style`] computes the driving-style
//! features the driver classifier clusters.
//!
//! This crate knows nothing of networks, transports, protobuf or libtorch
//! and writes no file (the one file it reads is a scenario TOML): seed and
//! scenario in, bit-identical traffic out.
//!
//! ```
//! use cusgail_sim::{scenario::Scenario, traffic::Simulation};
//! let scenario = Scenario::load("merge").unwrap();
//! let mut sim = Simulation::new(&scenario, 7);
//! for _ in 0..600 { sim.step(); }          // one simulated minute
//! assert!(!sim.vehicles().is_empty());
//! ```

#![forbid(unsafe_code)]

pub mod calibration;
pub mod driver;
pub mod kinematics;
pub mod metrics;
pub mod observation;
pub mod realism;
pub mod rng;
pub mod road;
pub mod scenario;
pub mod style;
pub mod traffic;
pub mod vehicle;
