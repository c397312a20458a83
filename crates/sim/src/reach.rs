//! A synthetic visuomotor task: move a blue point onto a red dot that only the image shows.
//!
//! The low-dim observation is the point's own position; the target is visible only in the
//! camera images, so a policy must read the image to succeed. Small enough to train in seconds,
//! it is the overfit test of the whole policy stack.

use crate::env::{Env, EnvSpec, Step};
use manirep_data::{Image, Observation};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Parameters of the reach task.
#[derive(Clone, Debug)]
pub struct ReachConfig {
    /// Image side in pixels.
    pub resolution: usize,
    /// Largest move per step (world units; the arena is [0, 1]^2).
    pub max_speed: f32,
    /// Success radius.
    pub success_radius: f32,
    /// Episode length limit.
    pub max_steps: usize,
}

impl Default for ReachConfig {
    fn default() -> Self {
        Self {
            resolution: 24,
            max_speed: 0.06,
            success_radius: 0.06,
            max_steps: 30,
        }
    }
}

/// The reach task.
pub struct Reach {
    cfg: ReachConfig,
    spec: EnvSpec,
    agent: [f32; 2],
    target: [f32; 2],
    steps: usize,
    rng: ChaCha8Rng,
}

impl Reach {
    /// A new task (call [`Env::reset`] before stepping).
    pub fn new(cfg: ReachConfig) -> Self {
        let spec = EnvSpec {
            task: "reach".into(),
            cameras: vec!["top".into(), "wrist".into()],
            image_size: (cfg.resolution, cfg.resolution),
            low_dim: 2,
            action_dim: 2,
            action_low: vec![0.0, 0.0],
            action_high: vec![1.0, 1.0],
            max_steps: cfg.max_steps,
        };
        Self {
            cfg,
            spec,
            agent: [0.5; 2],
            target: [0.5; 2],
            steps: 0,
            rng: ChaCha8Rng::seed_from_u64(0),
        }
    }

    /// Distance between point and target.
    pub fn distance(&self) -> f32 {
        ((self.agent[0] - self.target[0]).powi(2) + (self.agent[1] - self.target[1]).powi(2)).sqrt()
    }

    /// Render a view centred at `centre` spanning `span` world units.
    fn render(&self, centre: [f32; 2], span: f32) -> Image {
        let n = self.cfg.resolution;
        let mut img = Image::new(n, n);
        let px = span / n as f32;
        for y in 0..n {
            for x in 0..n {
                let wx = centre[0] + (x as f32 + 0.5 - n as f32 / 2.0) * px;
                let wy = centre[1] + (y as f32 + 0.5 - n as f32 / 2.0) * px;
                let d = |p: [f32; 2]| ((wx - p[0]).powi(2) + (wy - p[1]).powi(2)).sqrt();
                let inside = (0.0..=1.0).contains(&wx) && (0.0..=1.0).contains(&wy);
                let rgb = if d(self.agent) < 0.06 {
                    [40, 60, 230]
                } else if d(self.target) < 0.09 {
                    [230, 40, 40]
                } else if inside {
                    [245, 245, 245]
                } else {
                    [90, 90, 90]
                };
                let o = (y * n + x) * 3;
                img.data[o..o + 3].copy_from_slice(&rgb);
            }
        }
        img
    }

    fn observe(&self) -> Observation {
        Observation {
            images: vec![self.render([0.5, 0.5], 1.0), self.render(self.agent, 0.5)],
            low_dim: self.agent.to_vec(),
            goal: Vec::new(),
        }
    }
}

impl Env for Reach {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Observation {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        self.agent = [
            self.rng.random_range(0.1..0.9),
            self.rng.random_range(0.1..0.9),
        ];
        loop {
            self.target = [
                self.rng.random_range(0.15..0.85),
                self.rng.random_range(0.15..0.85),
            ];
            if self.distance() > 0.35 {
                break;
            }
        }
        self.steps = 0;
        self.observe()
    }

    fn step(&mut self, action: &[f32]) -> Step {
        let goal = [action[0].clamp(0.0, 1.0), action[1].clamp(0.0, 1.0)];
        let (dx, dy) = (goal[0] - self.agent[0], goal[1] - self.agent[1]);
        let len = (dx * dx + dy * dy).sqrt();
        let k = if len > self.cfg.max_speed {
            self.cfg.max_speed / len
        } else {
            1.0
        };
        self.agent = [self.agent[0] + dx * k, self.agent[1] + dy * k];
        self.steps += 1;
        let dist = self.distance();
        let success = dist < self.cfg.success_radius;
        Step {
            obs: self.observe(),
            reward: (1.0 - dist / 0.5).clamp(0.0, 1.0),
            success,
            done: success || self.steps >= self.cfg.max_steps,
        }
    }

    fn state(&self) -> Vec<f32> {
        vec![self.agent[0], self.agent[1], self.target[0], self.target[1]]
    }

    fn expert_action(&mut self) -> Vec<f32> {
        // Head for the target, with some per-step variety in the aim.
        let jitter = 0.02;
        vec![
            self.target[0] + self.rng.random_range(-jitter..jitter),
            self.target[1] + self.rng.random_range(-jitter..jitter),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expert_solves_and_reset_is_seeded() {
        let mut env = Reach::new(ReachConfig::default());
        let a = env.reset(3);
        let mut solved = false;
        for _ in 0..env.spec().max_steps {
            let act = env.expert_action();
            let s = env.step(&act);
            if s.success {
                solved = true;
                break;
            }
        }
        assert!(solved);
        assert_eq!(env.reset(3), a);
        assert_ne!(env.reset(4), a);
    }
}
