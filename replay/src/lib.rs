//! `cusgail-replay`: the sample service between actors and the learner.
//!
//! Tables (`expert`, `rollout`, `generated`: [`state::Table`]) hold samples
//! column by column and serve batches; a samples-per-insert [`rate_limiter`] keeps actors and
//! learner in step; [`service`] is the gRPC face (schema handshake, guard
//! rails, blocking sampling) and [`routes`] how it is served (`Sample`
//! through the whole-column codec), [`shm`] the same ingest over iceoryx2 shared
//! memory for actors on this host, [`backoff`] slows a connection that keeps
//! sending what replay refuses, and [`checkpoint`] writes and restores
//! the tables atomically (the bearer-token guard is `cusgail_proto::auth`). Replay
//! stores and serves samples: it checks their schema, shapes and values, and
//! never interprets observations beyond that.

#![forbid(unsafe_code)]

pub mod backoff;
pub mod checkpoint;
pub mod config;
pub mod rate_limiter;
pub mod routes;
pub mod service;
pub mod shm;
pub mod state;
pub mod store;
pub mod tables;
