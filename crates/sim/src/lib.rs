//! Native tasks and the environment contract.
//!
//! Owns: the [`Env`] trait (reset by seed, step by action, privileged state), task
//! specifications, and native tasks with their scripted experts: [`pusht`] (the Diffusion
//! Policy benchmark with exact instance ids and optical flow), [`pickplace`] (a top-down
//! pick-and-place with a parallel gripper, the task the CPU-sized studies answer on) and the
//! synthetic [`reach`] task used to test the policy stack end to end.
//!
//! Must not know: policies, training or files. An environment only steps.

pub mod env;
pub mod pickplace;
pub mod pusht;
pub mod reach;
pub mod views;

pub use env::{Env, EnvSpec, FailureMode, Step};

/// Build a native task by name: `pusht[:VARIANT...][:N]`, `pickplace[:N]`, `reach[:N]` (N x N
/// camera images).
pub fn make(name: &str) -> Result<Box<dyn Env>, String> {
    let (task, arg) = name
        .split_once(':')
        .map_or((name, None), |(t, a)| (t, Some(a)));
    match task {
        "reach" => {
            let mut cfg = reach::ReachConfig::default();
            if let Some(a) = arg {
                cfg.resolution = parse_size(name, a)?;
            }
            Ok(Box::new(reach::Reach::new(cfg)))
        }
        "pickplace" => {
            let mut cfg = pickplace::PickPlaceConfig::default();
            if let Some(a) = arg {
                cfg.resolution = parse_size(name, a)?;
            }
            Ok(Box::new(pickplace::PickPlace::new(cfg)))
        }
        "pusht" => {
            let tokens: Vec<&str> = arg.map_or(Vec::new(), |a| a.split(':').collect());
            let (variant, size) = pusht::Variant::parse(name, &tokens)?;
            pusht::physics::available()?;
            let cfg = pusht::PushTConfig {
                variant,
                resolution: size.unwrap_or(96),
                ..Default::default()
            };
            Ok(Box::new(pusht::PushT::new(cfg)))
        }
        _ => Err(format!(
            "unknown task '{name}' (native tasks: pusht[:shadow][:clutter][:light][:ood-object][:ood-dim][:SIZE], pickplace[:SIZE], reach[:SIZE])"
        )),
    }
}

/// An image side in 8..=512 from the `:N` of task `name`.
fn parse_size(name: &str, a: &str) -> Result<usize, String> {
    a.parse()
        .ok()
        .filter(|r: &usize| (8..=512).contains(r))
        .ok_or_else(|| format!("task '{name}': '{a}' is not an image size in 8..=512"))
}
