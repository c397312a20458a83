//! PushT's appearance variants, selected by name: `pusht`, `pusht:shadow`, `pusht:clutter`,
//! `pusht:light`, any combination (`pusht:shadow:clutter`), the out-of-distribution knobs
//! `ood-object` and `ood-dim`, and an image size (`pusht:64`).
//!
//! A variant changes only what the cameras see, never the dynamics or the scenario: seed `s`
//! puts agent and block in the same place in every variant, and its appearance is drawn from a
//! stream of its own, so a diagnostic can compare variants scenario by scenario.

use super::colors;
use super::geometry::Pose;
use super::ids;
use super::render::{Item, Light, Shape};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Which appearance changes are on.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Variant {
    /// Cast shadows from a point light whose position varies per episode.
    pub shadow: bool,
    /// Distractor objects on the floor that are not part of the task.
    pub clutter: bool,
    /// Light intensity jittered per episode.
    pub light: bool,
    /// Out of distribution: a nuisance object of an unseen colour and shape at a random place.
    pub ood_object: bool,
    /// Out of distribution: the light intensity shifted down by this fraction (0 = off).
    pub ood_dim: f32,
}

/// Fraction by which `ood-dim` lowers the light.
pub const OOD_DIM: f32 = 0.4;

/// Per-episode appearance drawn from a variant.
#[derive(Clone, Debug, Default)]
pub struct Appearance {
    /// Shadow-casting light.
    pub light: Option<Light>,
    /// Brightness factor.
    pub intensity: f32,
    /// Items on the floor that are not part of the task.
    pub decals: Vec<Item>,
}

impl Variant {
    /// Parse the part of a task name after `pusht`: tokens separated by ':' (a number is the
    /// image size). Returns the variant and the size, if one was given.
    pub fn parse(name: &str, tokens: &[&str]) -> Result<(Self, Option<usize>), String> {
        let mut v = Self::default();
        let mut size = None;
        for &t in tokens {
            match t {
                "shadow" => v.shadow = true,
                "clutter" => v.clutter = true,
                "light" => v.light = true,
                "ood-object" => v.ood_object = true,
                "ood-dim" => v.ood_dim = OOD_DIM,
                _ => match t.parse::<usize>() {
                    Ok(n) if (16..=1024).contains(&n) => size = Some(n),
                    _ => {
                        return Err(format!(
                            "task '{name}': unknown PushT option '{t}' (options: shadow, clutter, light, ood-object, ood-dim, or an image size in 16..=1024)"
                        ));
                    }
                },
            }
        }
        Ok((v, size))
    }

    /// The canonical task name of this variant at image size `size`.
    pub fn task_name(&self, size: usize) -> String {
        let mut name = String::from("pusht");
        for (on, token) in [
            (self.shadow, "shadow"),
            (self.clutter, "clutter"),
            (self.light, "light"),
            (self.ood_object, "ood-object"),
            (self.ood_dim > 0.0, "ood-dim"),
        ] {
            if on {
                name.push(':');
                name.push_str(token);
            }
        }
        if size != 96 {
            name.push_str(&format!(":{size}"));
        }
        name
    }

    /// The appearance of scenario `seed`.
    pub fn appearance(&self, seed: u64) -> Appearance {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xa99e_a4a1_ce5e_ed00);
        let light = self.shadow.then(|| Light {
            position: [
                rng.random_range(0.0..512.0),
                rng.random_range(0.0..512.0),
                rng.random_range(400.0..900.0),
            ],
            shadow: rng.random_range(0.3..0.55),
        });
        let mut intensity = if self.light {
            rng.random_range(0.75..1.25)
        } else {
            1.0
        };
        intensity *= 1.0 - self.ood_dim;
        let mut decals = Vec::new();
        if self.clutter {
            let n = rng.random_range(2..=4u8);
            for k in 0..n {
                let color = colors::DISTRACTORS[rng.random_range(0..colors::DISTRACTORS.len())];
                decals.push(random_decal(&mut rng, ids::DISTRACTOR + k, color));
            }
        }
        if self.ood_object {
            let mut item = random_decal(&mut rng, ids::NUISANCE, colors::NUISANCE);
            // A hexagon: a shape no distractor has.
            let r = rng.random_range(18.0..28.0);
            item.shapes = vec![Shape::Polygon(
                (0..6)
                    .map(|i| {
                        let a = std::f64::consts::TAU * i as f64 / 6.0;
                        [r * a.cos(), r * a.sin()]
                    })
                    .collect(),
            )];
            decals.push(item);
        }
        Appearance {
            light,
            intensity,
            decals,
        }
    }
}

/// A disk, square or triangle lying on the floor somewhere in the arena.
fn random_decal(rng: &mut ChaCha8Rng, id: u8, color: [u8; 3]) -> Item {
    let r: f64 = rng.random_range(10.0..22.0);
    let shape = match rng.random_range(0..3) {
        0 => Shape::Circle { radius: r },
        1 => Shape::Polygon(vec![[-r, -r], [r, -r], [r, r], [-r, r]]),
        _ => Shape::Polygon(
            (0..3)
                .map(|i| {
                    let a = std::f64::consts::TAU * i as f64 / 3.0;
                    [r * a.cos(), r * a.sin()]
                })
                .collect(),
        ),
    };
    Item {
        id,
        shapes: vec![shape],
        pose: Pose::new(
            rng.random_range(40.0..472.0),
            rng.random_range(40.0..472.0),
            rng.random_range(0.0..std::f64::consts::TAU),
        ),
        color,
        height: 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        let (v, size) =
            Variant::parse("pusht:clutter:shadow:64", &["clutter", "shadow", "64"]).expect("valid");
        assert!(v.shadow && v.clutter && !v.light);
        assert_eq!(size, Some(64));
        assert_eq!(v.task_name(64), "pusht:shadow:clutter:64");
        let err = Variant::parse("pusht:fog", &["fog"]).unwrap_err();
        assert!(err.contains("'fog'"), "{err}");
    }

    #[test]
    fn appearance_is_seeded() {
        let v = Variant {
            shadow: true,
            clutter: true,
            light: true,
            ..Variant::default()
        };
        let (a, b) = (v.appearance(3), v.appearance(3));
        assert_eq!(a.light, b.light);
        assert_eq!(a.decals, b.decals);
        assert_ne!(v.appearance(4).light, a.light);
        assert!(a.light.is_some() && !a.decals.is_empty());
        assert!((0.75..1.25).contains(&a.intensity));
    }
}
