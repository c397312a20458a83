//! Native tasks and the environment contract.
//!
//! Owns: the [`Env`] trait (reset by seed, step by action, privileged state), task
//! specifications, and native tasks with their scripted experts. Today that is the synthetic
//! [`reach`] task used to test the policy stack end to end.
//!
//! Must not know: policies, training or files. An environment only steps.

pub mod env;
pub mod pusht;
pub mod reach;

pub use env::{Env, EnvSpec, Step};

/// Build a native task by name: `reach`, or `reach:N` for N x N camera images.
pub fn make(name: &str) -> Result<Box<dyn Env>, String> {
    let (task, arg) = name
        .split_once(':')
        .map_or((name, None), |(t, a)| (t, Some(a)));
    match task {
        "reach" => {
            let mut cfg = reach::ReachConfig::default();
            if let Some(a) = arg {
                cfg.resolution = a
                    .parse()
                    .ok()
                    .filter(|&r: &usize| (8..=512).contains(&r))
                    .ok_or_else(|| {
                        format!("task '{name}': '{a}' is not an image size in 8..=512")
                    })?;
            }
            Ok(Box::new(reach::Reach::new(cfg)))
        }
        _ => Err(format!(
            "unknown task '{name}' (native tasks: reach, reach:N)"
        )),
    }
}
