//! # sitecrew-actor
//!
//! The actor process: it steps many `sitecrew-env` environments as one `VecEnv`, runs the policy
//! on every robot in one batched forward pass, and writes (observation, action, reward, ...) rollouts
//! straight into iceoryx2 shared memory, swapping in new weights while it runs.
//!
//! Status: the workspace skeleton; the process arrives with the actor–learner issue.
