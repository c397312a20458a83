//! Draws a synthetic filmstrip, a block pushed across a walled table by a round agent, with
//! instance ids and optical flow, and writes it to /tmp/demo_strip.png (or the path given as
//! the first argument).
//!
//! cargo run -p manirep-viz --example demo_strip [-- OUT.png]

use std::path::PathBuf;

use manirep_data::Image;
use manirep_viz::{FilmFrame, FilmOptions, filmstrip, write_png};

const H: usize = 32;
const W: usize = 32;
const STEPS: usize = 12;

/// One rendered time step: colours, ids and flow.
struct Step {
    rgb: Image,
    ids: Vec<u8>,
    flow: Vec<f32>,
}

fn render(t: usize) -> Step {
    let mut rgb = Image::new(H, W);
    let mut ids = vec![0u8; H * W];
    let mut flow = vec![0.0f32; H * W * 2];
    // The block moves 1 px right per step and drifts down every other step; the agent follows
    // it from the left at the same speed.
    let (bu, bv) = (1.0f32, 0.5f32);
    let bx = 8.0 + bu * t as f32;
    let by = 10.0 + bv * t as f32;
    let (ax, ay) = (bx - 4.0, by + 3.0);
    for y in 0..H {
        for x in 0..W {
            let i = y * W + x;
            let (fx, fy) = (x as f32 + 0.5, y as f32 + 0.5);
            let (id, color, motion) = if x < 2 || y < 2 || x >= W - 2 || y >= H - 2 {
                (1, [90, 90, 100], (0.0, 0.0))
            } else if (fx - ax).hypot(fy - ay) < 2.5 {
                (4, [40, 90, 220], (bu, bv))
            } else if fx >= bx && fx < bx + 7.0 && fy >= by && fy < by + 7.0 {
                (3, [200, 200, 200], (bu, bv))
            } else if (22..28).contains(&x) && (20..28).contains(&y) {
                (2, [60, 150, 70], (0.0, 0.0))
            } else {
                // Floor with a faint checker so the upscaling is visible.
                let shade = if (x / 4 + y / 4) % 2 == 0 { 150 } else { 140 };
                (0, [shade, shade - 10, shade - 25], (0.0, 0.0))
            };
            ids[i] = id;
            rgb.data[i * 3..i * 3 + 3].copy_from_slice(&color);
            flow[i * 2] = motion.0;
            flow[i * 2 + 1] = motion.1;
        }
    }
    // A distractor spinning in place in the top-right corner: flow tangent to its centre.
    let (cx, cy) = (25.0f32, 7.0f32);
    for y in 3..12 {
        for x in 20..30 {
            let (dx, dy) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
            if dx.hypot(dy) < 3.5 {
                let i = y * W + x;
                ids[i] = 5;
                rgb.data[i * 3..i * 3 + 3].copy_from_slice(&[220, 120, 40]);
                flow[i * 2] = -dy * 0.6;
                flow[i * 2 + 1] = dx * 0.6;
            }
        }
    }
    Step { rgb, ids, flow }
}

fn main() -> anyhow::Result<()> {
    let out = std::env::args_os()
        .nth(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/tmp/demo_strip.png"));
    let steps: Vec<Step> = (0..STEPS).map(render).collect();
    let frames: Vec<FilmFrame> = steps
        .iter()
        .enumerate()
        .map(|(t, s)| FilmFrame {
            rgb: &s.rgb,
            ids: Some(&s.ids),
            mask: None,
            flow: Some(&s.flow),
            label: format!("t={t}"),
        })
        .collect();
    let opts = FilmOptions {
        scale: 3,
        max_columns: 6,
        flow_max: None,
        title: "demo: agent pushes block (rgb / ids / flow)".into(),
        id_names: vec![
            (1, "walls".into()),
            (2, "goal".into()),
            (3, "block".into()),
            (4, "agent".into()),
            (5, "distractor".into()),
        ],
    };
    let canvas = filmstrip(&frames, &opts);
    write_png(&out, &canvas)?;
    println!(
        "wrote {} ({}x{})",
        out.display(),
        canvas.width,
        canvas.height
    );
    Ok(())
}
