//! The learner's gRPC server: thin handlers ([`service`]) over the trainer's shared state, and
//! the `Join` answer ([`join`]).

pub mod join;
pub mod service;

pub use join::JoinTemplate;
pub use service::LearnerService;
