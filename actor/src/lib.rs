//! # sitecrew-actor
//!
//! The actor process: it steps many `sitecrew-env` environments as one `VecEnv`, runs the policy
//! on every robot in one batched forward pass, and writes (observation, action, reward, ...) rollouts
//! straight into iceoryx2 shared memory, swapping in new weights while it runs.
//!
//! **Receives** a run id (the iceoryx2 bus of a training run), a scenario and the latest weights
//! of the policy and critic (a weights message, read in place). **Produces** rollout chunks of
//! `T` steps — observations, critic inputs, masks, actions, log-probabilities, rewards,
//! done/truncated flags, policy versions, whether each drive command moved its robot — written
//! straight into shared memory, and
//! one episode record per finished episode. [`kernel`] is the batched inference;
//! [`process`] the loop.

pub mod kernel;
pub mod process;

pub use process::{ActorArgs, ActorError, ActorReport};
