//! # sitecrew-learner
//!
//! The learner process: it gathers `samples_per_update` (the paper's T^th) rollout samples from
//! shared memory, runs PPO epochs with Adam on burn, publishes the new weights over the same bus and
//! writes checkpoints.
//!
//! Status: the workspace skeleton; the process arrives with the actor–learner issue.
