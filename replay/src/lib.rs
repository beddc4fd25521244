//! `cusgail-replay`: the sample service between actors and the learner.
//!
//! Tables (`expert`, `rollout`, `generated`) hold samples column by column
//! and serve batches; a samples-per-insert [`rate_limiter`] keeps actors and
//! learner in step. Replay stores and serves samples: it checks their schema,
//! shapes and values, and never interprets observations beyond that.

pub mod rate_limiter;
pub mod store;
pub mod tables;
