//! herd-learner: the learner role and the `herd` command-line tool.
//!
//! The distributed learner (gRPC service, trainer thread, checkpoints) is the next milestone;
//! this crate currently holds the benchmark harness behind `herd bench`.

pub mod bench;
