//! What crosses between actor and learner, and the actor's side of a
//! transport.
//!
//! An [`Episode`] goes to the learner; [`Weights`] come back. Nothing else
//! carries training data. Transports (in-process channel, shared memory,
//! gRPC) implement [`ActorLink`] here and the learner's counterpart there,
//! so the acting loop does not know which one it runs over.

use std::sync::Arc;

use cpl_common::episode::Episode;

/// A broadcast of the learner's agent network.
#[derive(Clone, Debug, PartialEq)]
pub struct Weights {
    /// Increases with every broadcast.
    pub version: u64,
    /// Curriculum stage the actors should now produce episodes for.
    pub stage: u8,
    /// Agents per episode in this stage (1 in stage 1).
    pub agents: usize,
    /// Exploration rate the actors should use.
    pub epsilon: f32,
    /// The agent network as a safetensors file, weights named `agent.*`.
    pub safetensors: Arc<Vec<u8>>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LinkError {
    #[error("the learner is gone: {0}")]
    Closed(String),
}

/// The actor's end of a transport.
pub trait ActorLink: Send {
    /// Hands an episode to the learner, waiting while the learner's queue
    /// is full.
    fn send_episode(&mut self, episode: Episode) -> Result<(), LinkError>;

    /// The newest weights if their version is above `have`, waiting for the
    /// first broadcast when `have` is `None`. `Ok(None)` means nothing newer.
    fn latest_weights(&mut self, have: Option<u64>) -> Result<Option<Arc<Weights>>, LinkError>;

    /// Whether the learner asked actors to stop.
    fn should_stop(&self) -> bool;
}
