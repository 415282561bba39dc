//! sitecrew's integration tests, as one test binary (it links once, and a new file is a module
//! here or it does not build): real `sitecrew` processes on the machine's cores, plus the check
//! that the actor's inference kernel computes what the learner's model does.
//!
//! Tests that start processes take a share of the cores ([`common::beside`]); those whose bars are
//! times or rates (learning within minutes, recovery within a second) take them all
//! ([`common::alone`]) and run with nothing beside them.

mod common;

mod bad_input;
mod bench;
mod chaos;
mod cli;
mod crash;
mod join;
mod no_loss;
mod ops;
mod parity;
mod plot;
mod resume;
mod rogue;
mod train_learns;
