//! How long the PushT renderer takes per 96 x 96 frame, so that rendering can be checked not to
//! dominate a physics step: `cargo run -p manirep-sim --example render_speed`.

use manirep_sim::pusht::geometry::{GOAL, Pose, T_PARTS};
use manirep_sim::pusht::render::{
    Camera, Frame, Item, Light, Scene, Shape, flow, flow_into, render_into,
};
use std::hint::black_box;
use std::time::Instant;

const FRAMES: usize = 20_000;

fn rect(w: f64, h: f64) -> Shape {
    let (a, b) = (w / 2.0, h / 2.0);
    Shape::Polygon(vec![[-a, -b], [a, -b], [a, b], [-a, b]])
}

fn t_shapes() -> Vec<Shape> {
    T_PARTS.iter().map(|p| Shape::Polygon(p.to_vec())).collect()
}

/// The benchmark scene: goal, four walls, block, agent and three distractors (11 items).
fn scene(block: Pose, agent: Pose) -> Scene {
    let item = |id, shapes, pose, color, height| Item {
        id,
        shapes,
        pose,
        color,
        height,
    };
    let wall = |id, w, h, x, y| {
        item(
            id,
            vec![rect(w, h)],
            Pose::new(x, y, 0.0),
            [90, 90, 100],
            25.0,
        )
    };
    Scene {
        floor: [235, 235, 230],
        items: vec![
            item(1, t_shapes(), GOAL, [140, 220, 140], 0.0),
            wall(2, 512.0, 10.0, 256.0, 5.0),
            wall(3, 512.0, 10.0, 256.0, 507.0),
            wall(4, 10.0, 512.0, 5.0, 256.0),
            wall(5, 10.0, 512.0, 507.0, 256.0),
            item(6, t_shapes(), block, [120, 140, 190], 30.0),
            item(
                7,
                vec![Shape::Circle { radius: 15.0 }],
                agent,
                [70, 110, 230],
                20.0,
            ),
            item(
                8,
                vec![rect(24.0, 18.0)],
                Pose::new(90.0, 420.0, 0.4),
                [200, 80, 60],
                12.0,
            ),
            item(
                9,
                vec![Shape::Polygon(vec![
                    [0.0, -14.0],
                    [12.0, 8.0],
                    [-12.0, 8.0],
                ])],
                Pose::new(420.0, 110.0, 1.1),
                [230, 190, 40],
                10.0,
            ),
            item(
                10,
                vec![Shape::Circle { radius: 9.0 }],
                Pose::new(400.0, 400.0, 0.0),
                [160, 60, 160],
                8.0,
            ),
        ],
        light: Some(Light {
            position: [140.0, 90.0, 700.0],
            shadow: 0.35,
        }),
        intensity: 1.0,
    }
}

/// Mean over all frames, and the best of the 1,000-frame batches (the machine's noise floor:
/// other processes only ever add time).
fn time(label: &str, mut f: impl FnMut(usize)) {
    const BATCH: usize = 1_000;
    for k in 0..200 {
        f(k);
    }
    let (mut total, mut best) = (0.0, f64::INFINITY);
    for b in 0..FRAMES / BATCH {
        let start = Instant::now();
        for k in b * BATCH..(b + 1) * BATCH {
            f(k);
        }
        let s = start.elapsed().as_secs_f64();
        total += s;
        best = best.min(s);
    }
    let (mean, best) = (total * 1e6 / FRAMES as f64, best * 1e6 / BATCH as f64);
    println!("{label:<34} mean {mean:7.2} us/frame   best batch {best:7.2} us/frame");
}

fn main() {
    let cam = Camera::top(96, 96);
    let wrist = |agent: &Pose| Camera {
        center: [agent.x, agent.y],
        span: 192.0,
        width: 96,
        height: 96,
    };
    let block = |k: usize| Pose::new(200.0 + (k % 50) as f64, 300.0, 0.6 + 0.01 * (k % 7) as f64);
    let agent = |k: usize| Pose::new(300.0 + (k % 40) as f64, 150.0, 0.0);
    let scenes: Vec<Scene> = (0..64).map(|k| scene(block(k), agent(k))).collect();
    let mut frame = Frame::new(96, 96);

    time("render_into top 96x96, light", |k| {
        render_into(black_box(&scenes[k % 64]), &cam, &mut frame);
        black_box(&frame.rgb.data);
    });
    let dark: Vec<Scene> = scenes
        .iter()
        .cloned()
        .map(|s| Scene { light: None, ..s })
        .collect();
    time("render_into top 96x96, no light", |k| {
        render_into(black_box(&dark[k % 64]), &cam, &mut frame);
        black_box(&frame.rgb.data);
    });
    time("render_into wrist 96x96, light", |k| {
        let s = &scenes[k % 64];
        render_into(black_box(s), &wrist(&s.items[6].pose), &mut frame);
        black_box(&frame.rgb.data);
    });

    render_into(&scenes[0], &cam, &mut frame);
    let ids = frame.ids.clone();
    time("flow top 96x96 (allocating)", |k| {
        black_box(flow(
            &scenes[0],
            black_box(&scenes[1 + k % 63]),
            &cam,
            &cam,
            &ids,
        ));
    });
    let mut out = vec![0.0; 96 * 96 * 2];
    time("flow_into top 96x96", |k| {
        flow_into(
            &scenes[0],
            black_box(&scenes[1 + k % 63]),
            &cam,
            &cam,
            &ids,
            &mut out,
        );
        black_box(&out);
    });
    let (c0, c1) = (
        wrist(&scenes[0].items[6].pose),
        wrist(&scenes[1].items[6].pose),
    );
    render_into(&scenes[0], &c0, &mut frame);
    let ids = frame.ids.clone();
    time("flow_into wrist 96x96 (moving)", |k| {
        flow_into(
            &scenes[0],
            black_box(&scenes[1 + k % 63]),
            &c0,
            &c1,
            &ids,
            &mut out,
        );
        black_box(&out);
    });
}
