//! LeRobot feature names against store keys.
//!
//! Import: a camera feature (`image` or `video`) becomes `image_<camera>`, the camera being
//! the feature name's last dot-separated part (`observation.images.top` -> `image_top`,
//! `observation.image` -> `image_image`); `observation.state` (the robot's proprioception)
//! becomes `agent_pos`, `observation.environment_state` becomes `state`, `action` stays; any
//! other feature loses an `observation.` or `next.` prefix and has its dots replaced by
//! underscores (`next.reward` -> `reward`). The importer records the mapping in the store's
//! `lerobot.keys` attribute, and the exporter uses it to restore the original names.
//!
//! Export of a store that was not imported: the reverse of the rules above
//! (`image_top` -> `observation.images.top`, `agent_pos` -> `observation.state`, `state` ->
//! `observation.environment_state`, `reward` / `done` / `success` -> `next.<key>`), and
//! `observation.<key>` for every other key.

use manirep_data::keys::{self, CameraArray};

/// The camera a visual feature names: its last dot-separated part.
pub fn camera_of_feature(feature: &str) -> &str {
    feature.rsplit('.').next().unwrap_or(feature)
}

/// The store key a LeRobot feature is imported as.
pub fn store_key_of_feature(feature: &str, visual: bool) -> String {
    if visual {
        return CameraArray::Image.key(&sanitize(camera_of_feature(feature)));
    }
    match feature {
        "observation.state" => keys::AGENT_POS.to_string(),
        "observation.environment_state" => keys::STATE.to_string(),
        _ => {
            let short = feature
                .strip_prefix("observation.")
                .or_else(|| feature.strip_prefix("next."))
                .unwrap_or(feature);
            sanitize(short)
        }
    }
}

/// The LeRobot feature a store key is exported as (a store that was not imported).
pub fn feature_of_store_key(key: &str) -> String {
    if let Some((CameraArray::Image, camera)) = CameraArray::parse(key) {
        return format!("observation.images.{camera}");
    }
    match key {
        keys::AGENT_POS => "observation.state".into(),
        keys::STATE => "observation.environment_state".into(),
        keys::ACTION => "action".into(),
        "reward" | "done" | "success" => format!("next.{key}"),
        _ => format!("observation.{key}"),
    }
}

/// A store key spells only letters, digits and underscores.
fn sanitize(name: &str) -> String {
    name.chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_map_both_ways() {
        assert_eq!(
            store_key_of_feature("observation.images.top", true),
            "image_top"
        );
        assert_eq!(
            store_key_of_feature("observation.image", true),
            "image_image"
        );
        assert_eq!(
            store_key_of_feature("observation.state", false),
            "agent_pos"
        );
        assert_eq!(store_key_of_feature("next.reward", false), "reward");
        assert_eq!(
            store_key_of_feature("observation.velocity.x", false),
            "velocity_x"
        );
        for key in [
            "image_top",
            "agent_pos",
            "state",
            "action",
            "reward",
            "done",
        ] {
            let f = feature_of_store_key(key);
            assert_eq!(store_key_of_feature(&f, key.starts_with("image_")), key);
        }
        assert_eq!(feature_of_store_key("mask_top"), "observation.mask_top");
    }
}
