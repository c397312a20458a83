//! Native tasks and the environment contract.
//!
//! Owns: the [`Env`] trait (reset by seed, step by action, privileged state), task
//! specifications, and native tasks with their scripted experts. Today that is the synthetic
//! [`reach`] task used to test the policy stack end to end.
//!
//! Must not know: policies, training or files. An environment only steps.

pub mod env;
pub mod reach;

pub use env::{Env, EnvSpec, Step};

/// Build a native task by name (e.g. `reach`).
pub fn make(name: &str) -> Result<Box<dyn Env>, String> {
    match name {
        "reach" => Ok(Box::new(reach::Reach::new(reach::ReachConfig::default()))),
        other => Err(format!("unknown task '{other}' (native tasks: reach)")),
    }
}
