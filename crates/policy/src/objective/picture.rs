//! Pictures of the objectives' predictions beside their ground truth, as RGB images.

use manirep_data::Image;

fn picture(h: usize, w: usize, mut f: impl FnMut(usize) -> [u8; 3]) -> Image {
    Image {
        height: h,
        width: w,
        data: (0..h * w).flat_map(&mut f).collect(),
    }
}

fn to_byte(x: f32) -> u8 {
    (x.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// An RGB picture from planar (3, h, w) values mapped to [0, 1] by `unit`.
pub fn rgb(planar: &[f32], h: usize, w: usize, unit: impl Fn(f32) -> f32) -> Image {
    let hw = h * w;
    picture(h, w, |i| {
        [0, 1, 2].map(|c| to_byte(unit(planar[c * hw + i])))
    })
}

/// A gray picture of (h, w) values in [0, 1].
pub fn gray(values: &[f32], h: usize, w: usize) -> Image {
    picture(h, w, |i| [to_byte(values[i]); 3])
}

/// Planar (2, h, w) flow, coloured by direction and by magnitude up to `max` pixels.
pub fn flow_picture(planar: &[f32], h: usize, w: usize, max: f32) -> Image {
    let hw = h * w;
    picture(h, w, |i| {
        manirep_viz::flow_color(planar[i], planar[hw + i], max)
    })
}

/// Crosses at the valid ones of `valid.len()` points given in [-1, 1] crop coordinates.
pub fn with_keypoints(mut img: Image, pts: &[f32], valid: &[f32], color: [u8; 3]) -> Image {
    let (h, w) = (img.height as isize, img.width as isize);
    for (k, &v) in valid.iter().enumerate() {
        if v < 0.5 {
            continue;
        }
        let u = ((pts[2 * k] + 1.0) / 2.0 * w as f32) as isize;
        let v = ((pts[2 * k + 1] + 1.0) / 2.0 * h as f32) as isize;
        for d in -2..=2isize {
            for (x, y) in [(u + d, v), (u, v + d)] {
                if (0..w).contains(&x) && (0..h).contains(&y) {
                    let i = (y * w + x) as usize * 3;
                    img.data[i..i + 3].copy_from_slice(&color);
                }
            }
        }
    }
    img
}
