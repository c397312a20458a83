//! Colour codes for optical flow and instance ids.

/// The colour of a flow vector (`du` along columns, `dv` along rows, in pixels).
///
/// Hue gives the direction on a colour wheel (+u red, +v yellow-green, -u cyan, -v violet,
/// with v pointing down the image), saturation gives `|(du, dv)| / max` clamped to 1, and the
/// value is always full, so zero motion is white. A `max` that is not positive saturates any
/// motion at all; non-finite components draw white.
pub fn flow_color(du: f32, dv: f32, max: f32) -> [u8; 3] {
    if !du.is_finite() || !dv.is_finite() {
        return [255, 255, 255];
    }
    let magnitude = du.hypot(dv);
    let saturation = if max > 0.0 {
        (magnitude / max).min(1.0)
    } else if magnitude > 0.0 {
        1.0
    } else {
        0.0
    };
    if saturation <= 0.0 {
        return [255, 255, 255];
    }
    let angle = dv.atan2(du); // (-pi, pi], 0 along +u
    let hue = angle.rem_euclid(std::f32::consts::TAU) / std::f32::consts::TAU * 6.0;
    hsv_full_value(hue, saturation)
}

/// HSV to RGB with value 1: `hue` in sextants [0, 6), `saturation` in [0, 1].
fn hsv_full_value(hue: f32, saturation: f32) -> [u8; 3] {
    let sextant = (hue.floor() as i32).rem_euclid(6);
    let frac = hue - hue.floor();
    let low = 1.0 - saturation;
    let falling = 1.0 - saturation * frac;
    let rising = 1.0 - saturation * (1.0 - frac);
    let (r, g, b) = match sextant {
        0 => (1.0, rising, low),
        1 => (falling, 1.0, low),
        2 => (low, 1.0, rising),
        3 => (low, falling, 1.0),
        4 => (rising, low, 1.0),
        _ => (1.0, low, falling),
    };
    let to_byte = |x: f32| (x.clamp(0.0, 1.0) * 255.0).round() as u8;
    [to_byte(r), to_byte(g), to_byte(b)]
}

/// Distinct colours for instance ids 1..; chosen to stay apart from each other and from black.
const PALETTE: [[u8; 3]; 12] = [
    [230, 60, 60],   // red
    [60, 180, 75],   // green
    [255, 200, 40],  // yellow
    [50, 110, 230],  // blue
    [245, 130, 40],  // orange
    [150, 70, 200],  // purple
    [70, 220, 230],  // cyan
    [240, 80, 220],  // magenta
    [180, 230, 60],  // lime
    [250, 180, 190], // pink
    [0, 130, 130],   // teal
    [170, 110, 40],  // brown
];

/// The fixed colour of instance id `id`: black for 0 (background, left untinted in overlays),
/// then a 12-colour palette that repeats for ids above 12.
pub fn id_color(id: u8) -> [u8; 3] {
    if id == 0 {
        [0, 0, 0]
    } else {
        PALETTE[(id as usize - 1) % PALETTE.len()]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn distance(a: [u8; 3], b: [u8; 3]) -> i32 {
        a.iter()
            .zip(&b)
            .map(|(x, y)| (i32::from(*x) - i32::from(*y)).abs())
            .sum()
    }

    #[test]
    fn zero_motion_is_white() {
        assert_eq!(flow_color(0.0, 0.0, 3.0), [255, 255, 255]);
        assert_eq!(flow_color(0.0, 0.0, 0.0), [255, 255, 255]);
        assert_eq!(flow_color(f32::NAN, 1.0, 3.0), [255, 255, 255]);
    }

    #[test]
    fn saturated_directions_are_distinct() {
        let max = 2.0;
        let dirs = [
            flow_color(max, 0.0, max),
            flow_color(-max, 0.0, max),
            flow_color(0.0, max, max),
            flow_color(0.0, -max, max),
        ];
        for c in dirs {
            // Fully saturated: some channel is at zero, another at full.
            assert_eq!(*c.iter().min().unwrap(), 0, "{c:?} not saturated");
            assert_eq!(*c.iter().max().unwrap(), 255, "{c:?} not at full value");
        }
        for i in 0..4 {
            for j in i + 1..4 {
                assert!(
                    distance(dirs[i], dirs[j]) >= 200,
                    "directions {i} and {j} too close: {:?} {:?}",
                    dirs[i],
                    dirs[j]
                );
            }
        }
        assert_eq!(dirs[0], [255, 0, 0], "+u is red");
    }

    #[test]
    fn opposite_directions_differ_and_half_magnitude_is_paler() {
        for k in 0..16 {
            let a = k as f32 / 16.0 * std::f32::consts::TAU;
            let (u, v) = (a.cos(), a.sin());
            let c = flow_color(u, v, 1.0);
            let o = flow_color(-u, -v, 1.0);
            assert!(distance(c, o) >= 255, "angle {a}: {c:?} vs {o:?}");
            let half = flow_color(0.5 * u, 0.5 * v, 1.0);
            assert!(*half.iter().min().unwrap() > *c.iter().min().unwrap());
        }
    }

    #[test]
    fn magnitude_beyond_max_clamps() {
        assert_eq!(flow_color(10.0, 0.0, 1.0), flow_color(1.0, 0.0, 1.0));
        assert_eq!(flow_color(-3.0, 4.0, 2.5), flow_color(-1.5, 2.0, 2.5));
        assert_ne!(flow_color(0.5, 0.0, 1.0), flow_color(1.0, 0.0, 1.0));
    }

    #[test]
    fn id_colors_are_distinct_and_background_black() {
        assert_eq!(id_color(0), [0, 0, 0]);
        for i in 1..=12u8 {
            assert!(distance(id_color(i), [0, 0, 0]) > 100);
            for j in i + 1..=12 {
                assert!(distance(id_color(i), id_color(j)) > 60, "{i} vs {j}");
            }
        }
        assert_eq!(id_color(13), id_color(1));
    }
}
