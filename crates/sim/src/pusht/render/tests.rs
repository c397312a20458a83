use super::super::geometry::T_PARTS;
use super::*;

const BLOCK: u8 = 2;
const GOAL_ID: u8 = 1;

fn t_item(id: u8, pose: Pose, color: [u8; 3], height: f64) -> Item {
    Item {
        id,
        shapes: T_PARTS.iter().map(|p| Shape::Polygon(p.to_vec())).collect(),
        pose,
        color,
        height,
    }
}

fn scene(items: Vec<Item>, light: Option<Light>) -> Scene {
    Scene {
        floor: [120, 120, 120],
        items,
        light,
        intensity: 1.0,
    }
}

/// Signed distance from `p` to the edge lines of a counter-clockwise convex polygon
/// (positive inside), in world units.
fn inside_margin(poly: &[Vec2], p: Vec2) -> f64 {
    (0..poly.len())
        .map(|k| {
            let (a, b) = (poly[k], poly[(k + 1) % poly.len()]);
            let (tx, ty) = (b[0] - a[0], b[1] - a[1]);
            (tx * (p[1] - a[1]) - ty * (p[0] - a[0])) / tx.hypot(ty)
        })
        .fold(f64::INFINITY, f64::min)
}

/// The T's outline as one (non-convex) polygon, body frame.
const T_OUTLINE: [Vec2; 8] = [
    [-60.0, 0.0],
    [60.0, 0.0],
    [60.0, 30.0],
    [15.0, 30.0],
    [15.0, 120.0],
    [-15.0, 120.0],
    [-15.0, 30.0],
    [-60.0, 30.0],
];

/// Distance from a body-local point inside the T to the T's outline; negative outside.
fn t_depth(local: Vec2) -> f64 {
    let inside = T_PARTS.iter().any(|part| inside_margin(part, local) > 0.0);
    let dist = (0..8)
        .map(|k| {
            let (a, b) = (T_OUTLINE[k], T_OUTLINE[(k + 1) % 8]);
            let (tx, ty) = (b[0] - a[0], b[1] - a[1]);
            let t = (((local[0] - a[0]) * tx + (local[1] - a[1]) * ty) / (tx * tx + ty * ty))
                .clamp(0.0, 1.0);
            (local[0] - a[0] - t * tx).hypot(local[1] - a[1] - t * ty)
        })
        .fold(f64::INFINITY, f64::min);
    if inside { dist } else { -dist }
}

fn centre(i: usize, j: usize) -> Vec2 {
    [j as f64 + 0.5, i as f64 + 0.5]
}

#[test]
fn camera_round_trip_and_matrix() {
    let top = Camera::top(96, 96);
    assert_eq!(top.world_to_pixel([0.0, 0.0]), [0.0, 0.0]);
    assert_eq!(top.world_to_pixel([512.0, 512.0]), [96.0, 96.0]);
    let cams = [
        top,
        Camera {
            center: [301.5, 97.25],
            span: 140.0,
            width: 64,
            height: 40,
        },
    ];
    for cam in cams {
        let m = cam.matrix();
        for p in [[0.0, 0.0], [12.5, -7.0], [400.0, 333.3], [-50.0, 600.0]] {
            let q = cam.world_to_pixel(p);
            let back = cam.pixel_to_world(q);
            assert!((back[0] - p[0]).abs() < 1e-9 && (back[1] - p[1]).abs() < 1e-9);
            let h = [
                m[0][0] * p[0] + m[0][1] * p[1] + m[0][2],
                m[1][0] * p[0] + m[1][1] * p[1] + m[1][2],
                m[2][0] * p[0] + m[2][1] * p[1] + m[2][2],
            ];
            assert!(
                (h[0] - q[0]).abs() < 1e-9 && (h[1] - q[1]).abs() < 1e-9,
                "{h:?} {q:?}"
            );
            assert_eq!(h[2], 1.0);
        }
    }
    // Non-square: the vertical span is span * height / width, so pixels stay square.
    let wide = Camera::top(96, 48);
    assert_eq!(wide.world_to_pixel([0.0, 128.0]), [0.0, 0.0]);
    assert_eq!(wide.world_to_pixel([512.0, 384.0]), [96.0, 48.0]);
}

#[test]
fn ids_agree_with_geometry() {
    let block = Pose::new(231.7, 248.3, 0.83);
    let goal = Pose::new(256.0, 256.0, std::f64::consts::FRAC_PI_4);
    let s = scene(
        vec![
            t_item(GOAL_ID, goal, [160, 220, 160], 0.0),
            t_item(BLOCK, block, [200, 60, 60], 30.0),
        ],
        Some(Light {
            position: [50.0, 80.0, 600.0],
            shadow: 0.5,
        }),
    );
    let parts = T_PARTS.map(|part| part.map(|p| block.apply(p)));
    for res in [96, 192] {
        let cam = Camera::top(res, res);
        let frame = render(&s, &cam);
        let (mut inside, mut outside) = (0, 0);
        for i in 0..res {
            for j in 0..res {
                let wp = cam.pixel_to_world(centre(i, j));
                let margins = parts.map(|part| inside_margin(&part, wp));
                let id = frame.ids[i * res + j];
                if margins.iter().any(|&m| m > 1e-6) {
                    assert_eq!(
                        id, BLOCK,
                        "pixel ({i}, {j}) at {res} px is inside the block"
                    );
                    inside += 1;
                } else if margins.iter().all(|&m| m < -1e-6) {
                    assert_ne!(id, BLOCK, "pixel ({i}, {j}) at {res} px is outside");
                    outside += 1;
                }
            }
        }
        // The block covers 6300 / 512^2 of the image.
        let expected = 6300.0 / (512.0 * 512.0) * (res * res) as f64;
        assert!(
            (inside as f64 - expected).abs() < 0.1 * expected,
            "{inside} vs {expected}"
        );
        assert!(outside > res * res / 2);
        assert!(frame.ids.contains(&GOAL_ID));
    }
}

struct Warp {
    /// Block pixels at least 1.5 px inside whose warped centre lands in the image.
    checked: usize,
    /// Of those, how many land on the block in the next frame.
    on_block: usize,
    /// Mean absolute colour difference (per channel) of the bilinear sample.
    mae: f64,
}

fn bilinear(img: &Image, q: Vec2) -> [f64; 3] {
    let (x, y) = (q[0] - 0.5, q[1] - 0.5);
    let (j0, i0) = (x.floor(), y.floor());
    let (fx, fy) = (x - j0, y - y.floor());
    let at = |i: f64, j: f64, c: usize| {
        let i = (i.max(0.0) as usize).min(img.height - 1);
        let j = (j.max(0.0) as usize).min(img.width - 1);
        img.data[3 * (i * img.width + j) + c] as f64
    };
    [0, 1, 2].map(|c| {
        (1.0 - fy) * ((1.0 - fx) * at(i0, j0, c) + fx * at(i0, j0 + 1.0, c))
            + fy * ((1.0 - fx) * at(i0 + 1.0, j0, c) + fx * at(i0 + 1.0, j0 + 1.0, c))
    })
}

fn check_warp(a: &Frame, b: &Frame, cam: &Camera, block: &Pose, flow: &[f32], res: usize) -> Warp {
    let (mut checked, mut on_block, mut err) = (0, 0, 0.0);
    let margin = 1.5 / cam.scale();
    for i in 0..res {
        for j in 0..res {
            let k = i * res + j;
            let q = centre(i, j);
            if a.ids[k] != BLOCK || t_depth(block.inverse_apply(cam.pixel_to_world(q))) < margin {
                continue;
            }
            let t = [q[0] + flow[2 * k] as f64, q[1] + flow[2 * k + 1] as f64];
            if !(t[0] >= 0.0 && t[1] >= 0.0 && t[0] < res as f64 && t[1] < res as f64) {
                continue;
            }
            checked += 1;
            if b.ids[t[1] as usize * res + t[0] as usize] == BLOCK {
                on_block += 1;
            }
            let sample = bilinear(&b.rgb, t);
            for (s, &c) in sample.iter().zip(&a.rgb.data[3 * k..3 * k + 3]) {
                err += (s - c as f64).abs();
            }
        }
    }
    Warp {
        checked,
        on_block,
        mae: err / (3 * checked.max(1)) as f64,
    }
}

/// Rigid motion of the block by `d` and `turn` about `pivot`; the camera shifts by (2, 1).
fn flow_case(d: Vec2, turn: f64, pivot: Vec2, control: bool) {
    let res = 96;
    let block = Pose::new(231.7, 268.3, 0.41);
    let (s, c) = turn.sin_cos();
    let (rx, ry) = (block.x - pivot[0], block.y - pivot[1]);
    let moved = Pose::new(
        pivot[0] + c * rx - s * ry + d[0],
        pivot[1] + s * rx + c * ry + d[1],
        block.angle + turn,
    );
    let goal = t_item(GOAL_ID, Pose::new(256.0, 256.0, 0.78), [160, 220, 160], 0.0);
    let prev = scene(
        vec![goal.clone(), t_item(BLOCK, block, [200, 60, 60], 0.0)],
        None,
    );
    let next = scene(vec![goal, t_item(BLOCK, moved, [200, 60, 60], 0.0)], None);
    let cam0 = Camera::top(res, res);
    let cam1 = Camera {
        center: [258.0, 257.0],
        ..cam0
    };
    let (a, b) = (render(&prev, &cam0), render(&next, &cam1));
    let fl = flow(&prev, &next, &cam0, &cam1, &a.ids);
    assert_eq!(fl.len(), res * res * 2);

    let w = check_warp(&a, &b, &cam0, &block, &fl, res);
    assert!(w.checked > 40, "{} block pixels checked", w.checked);
    assert!(
        w.on_block as f64 >= 0.99 * w.checked as f64,
        "{} of {} land on the block",
        w.on_block,
        w.checked
    );
    assert!(w.mae < 2.0, "colour error {}", w.mae);

    // Static points (floor and the goal, which never moves) flow by the camera shift.
    let shift = [-2.0 * cam0.scale(), -cam0.scale()];
    let mut statics = 0;
    for (k, &id) in a.ids.iter().enumerate() {
        if id != BLOCK {
            statics += 1;
            assert!((fl[2 * k] as f64 - shift[0]).abs() < 1e-4, "{}", fl[2 * k]);
            assert!(
                (fl[2 * k + 1] as f64 - shift[1]).abs() < 1e-4,
                "{}",
                fl[2 * k + 1]
            );
        }
    }
    assert!(statics > res * res / 2);

    if control {
        // The check is sharp enough to reject a flow that ignores the block's motion.
        let still: Vec<f32> = shift
            .iter()
            .cycle()
            .take(2 * res * res)
            .map(|&x| x as f32)
            .collect();
        let w = check_warp(&a, &b, &cam0, &block, &still, res);
        assert!(
            (w.on_block as f64) < 0.99 * w.checked as f64 || w.mae >= 2.0,
            "a static flow passes too: {} of {}, error {}",
            w.on_block,
            w.checked,
            w.mae
        );
    }
}

#[test]
fn flow_warps_frame_onto_next() {
    flow_case([3.0, -2.0], 0.05, [250.0, 300.0], false);
    flow_case([14.0, -9.0], 0.12, [180.0, 330.0], true);
}

#[test]
fn shadows_darken_floor_and_goal_only() {
    let block = Pose::new(300.0, 280.0, 0.3);
    let items = vec![
        t_item(GOAL_ID, Pose::new(340.0, 330.0, 0.3), [160, 220, 160], 0.0),
        t_item(BLOCK, block, [230, 230, 240], 80.0),
        Item {
            id: 3,
            shapes: vec![Shape::Circle { radius: 15.0 }],
            pose: Pose::new(150.0, 380.0, 0.0),
            color: [250, 250, 250],
            height: 40.0,
        },
    ];
    let light = Light {
        position: [120.0, 100.0, 400.0],
        shadow: 0.5,
    };
    let cam = Camera::top(96, 96);
    let floor = [120u8, 120, 120];
    let lit = render(&scene(items.clone(), Some(light.clone())), &cam);
    let dark = render(&scene(items, None), &cam);
    assert_eq!(lit.ids, dark.ids, "shadows must not change ids");

    let px = |f: &Frame, k: usize| [0, 1, 2].map(|c| f.rgb.data[3 * k + c]);
    let darker = |p: [u8; 3], than: [u8; 3]| (0..3).all(|c| p[c] < than[c]);
    let mut shaded = Vec::new();
    let mut shaded_goal = 0;
    for (k, &id) in lit.ids.iter().enumerate() {
        if id == 0 && darker(px(&lit, k), floor) {
            shaded.push(k);
        }
        if id == GOAL_ID && darker(px(&lit, k), [160, 220, 160]) {
            shaded_goal += 1;
        }
        if id == 0 {
            assert!(
                !darker(px(&dark, k), floor),
                "unlit floor pixel {k} is darker"
            );
        }
        if (id == BLOCK && px(&dark, k) == [230, 230, 240]) || (id == 3 && px(&dark, k) == [250; 3])
        {
            assert_eq!(px(&lit, k), px(&dark, k), "shadow on a raised item at {k}");
        }
    }
    assert!(shaded.len() > 20, "{} shaded floor pixels", shaded.len());
    assert!(shaded_goal > 0, "the goal lies in the block's shadow");
    // Shadows fall away from the light: shaded pixels are farther from it than the block.
    let lp = cam.world_to_pixel([light.position[0], light.position[1]]);
    let bp = cam.world_to_pixel(block.apply([0.0, 45.0]));
    let mean = shaded
        .iter()
        .map(|&k| {
            let q = centre(k / 96, k % 96);
            (q[0] - lp[0]).hypot(q[1] - lp[1])
        })
        .sum::<f64>()
        / shaded.len() as f64;
    assert!(mean > (bp[0] - lp[0]).hypot(bp[1] - lp[1]), "{mean}");
    // Without a light, every floor pixel far from the items is exactly the floor colour.
    assert!(
        dark.ids
            .iter()
            .zip(dark.rgb.data.chunks(3))
            .any(|(&id, p)| id == 0 && p == floor)
    );
}

#[test]
fn seams_between_parts_are_invisible_and_intensity_scales() {
    // An axis-aligned T whose seam falls mid-pixel: pixels along the seam must be the block
    // colour, not a mix with the floor.
    let pose = Pose::new(256.0 + 0.37, 256.0 - 30.0 + 0.5 * 512.0 / 96.0, 0.0);
    let mut s = scene(vec![t_item(BLOCK, pose, [200, 60, 60], 0.0)], None);
    let cam = Camera::top(96, 96);
    let f = render(&s, &cam);
    let seam_row = cam.world_to_pixel(pose.apply([0.0, 30.0]))[1].floor() as usize;
    let col = cam.world_to_pixel(pose.apply([0.0, 30.0]))[0].floor() as usize;
    for j in col - 1..=col + 1 {
        let k = seam_row * 96 + j;
        assert_eq!(
            &f.rgb.data[3 * k..3 * k + 3],
            &[200, 60, 60],
            "seam at column {j}"
        );
    }
    s.intensity = 1.5;
    let g = render(&s, &cam);
    let k = seam_row * 96 + col;
    assert_eq!(&g.rgb.data[3 * k..3 * k + 3], &[255, 90, 90]);
    assert_eq!(&g.rgb.data[..3], &[180, 180, 180]);
}

#[test]
fn render_into_matches_render_and_clips() {
    // Items partly or wholly outside the image, a circle and a reversed polygon.
    let items = vec![
        Item {
            id: 5,
            shapes: vec![Shape::Polygon(vec![
                [0.0, 0.0],
                [0.0, 40.0],
                [40.0, 40.0],
                [40.0, 0.0],
            ])],
            pose: Pose::new(-5.0, 420.0, 0.2),
            color: [10, 20, 30],
            height: 10.0,
        },
        Item {
            id: 6,
            shapes: vec![Shape::Circle { radius: 15.0 }],
            pose: Pose::new(505.0, 70.0, 0.0),
            color: [250, 0, 0],
            height: 10.0,
        },
        Item {
            id: 7,
            shapes: vec![Shape::Circle { radius: 15.0 }],
            pose: Pose::new(-500.0, -500.0, 0.0),
            color: [0, 250, 0],
            height: 10.0,
        },
    ];
    let s = scene(
        items,
        Some(Light {
            position: [256.0, 256.0, 300.0],
            shadow: 0.3,
        }),
    );
    let cam = Camera::top(64, 48);
    let once = render(&s, &cam);
    let mut frame = Frame::new(7, 3);
    render_into(&s, &cam, &mut frame);
    render_into(&s, &cam, &mut frame);
    assert_eq!(frame.rgb, once.rgb);
    assert_eq!(frame.ids, once.ids);
    assert!(frame.scratch.mask.values.iter().all(|&m| m == 0.0));
    assert!(once.ids.contains(&5) && once.ids.contains(&6) && !once.ids.contains(&7));
    // The reversed square is filled: the pixel at its centre has its colour.
    let c = cam.world_to_pixel(Pose::new(-5.0, 420.0, 0.2).apply([20.0, 20.0]));
    let k = c[1] as usize * 64 + c[0] as usize;
    assert_eq!(once.ids[k], 5);
}

/// Convex hull (counter-clockwise in a y-up frame), by the monotone chain: the reference
/// the renderer's linear-time shadow outlines are checked against.
fn hull_of(mut pts: Vec<Vec2>) -> Vec<Vec2> {
    pts.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    let turn =
        |o: Vec2, a: Vec2, b: Vec2| (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
    let mut hull: Vec<Vec2> = Vec::new();
    for pass in [pts.clone(), pts.iter().rev().copied().collect()] {
        let start = hull.len();
        for p in pass {
            while hull.len() >= start + 2
                && turn(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0
            {
                hull.pop();
            }
            hull.push(p);
        }
        hull.pop();
    }
    hull
}

/// Signed distance (pixels, positive inside) of pixel point `q` to a shape of an item, by
/// the definition: minimum over the edge lines, or radius minus distance.
fn shape_distance(shape: &Shape, pose: &Pose, cam: &Camera, q: Vec2) -> f64 {
    match shape {
        Shape::Polygon(vs) => {
            let mut pts: Vec<Vec2> = vs
                .iter()
                .map(|&v| cam.world_to_pixel(pose.apply(v)))
                .collect();
            if signed_area(&pts) < 0.0 {
                pts.reverse();
            }
            inside_margin(&pts, q)
        }
        Shape::Circle { radius } => {
            let c = cam.world_to_pixel([pose.x, pose.y]);
            radius * cam.scale() - (q[0] - c[0]).hypot(q[1] - c[1])
        }
    }
}

/// The renderer without lights, pixel by pixel from its definition (no spans, plateaus,
/// replayed rows or culling), in floating point: colours, ids, and per pixel the smallest
/// |distance| to any outline (ids are ambiguous where it vanishes).
fn reference(scene: &Scene, cam: &Camera) -> (Vec<[f64; 3]>, Vec<u8>, Vec<f64>) {
    let n = cam.width * cam.height;
    let floor = lit(scene.floor, scene.intensity).map(f64::from);
    let (mut rgb, mut ids, mut tie) = (vec![floor; n], vec![0u8; n], vec![f64::INFINITY; n]);
    let order = scene
        .items
        .iter()
        .filter(|it| !raised(it))
        .chain(scene.items.iter().filter(|it| raised(it)));
    for item in order {
        let color = lit(item.color, scene.intensity).map(f64::from);
        for k in 0..n {
            let q = centre(k / cam.width, k % cam.width);
            let (mut cover, mut inside) = (0.0, false);
            for shape in &item.shapes {
                let d = shape_distance(shape, &item.pose, cam, q);
                cover += (0.5 + d).clamp(0.0, 1.0);
                inside |= d > 0.0;
                tie[k] = tie[k].min(d.abs());
            }
            let cover = f64::min(cover, 1.0);
            for c in 0..3 {
                rgb[k][c] += (color[c] - rgb[k][c]) * cover;
            }
            if inside {
                ids[k] = item.id;
            }
        }
    }
    (rgb, ids, tie)
}

fn random_item(rng: &mut rand_chacha::ChaCha8Rng, id: u8) -> Item {
    use rand::Rng;
    let pose = Pose::new(
        rng.random_range(-60.0..570.0),
        rng.random_range(-60.0..570.0),
        match rng.random_range(0..4) {
            0 => 0.0,
            1 => std::f64::consts::FRAC_PI_2,
            _ => rng.random_range(-3.2..3.2),
        },
    );
    let shapes = match rng.random_range(0..5) {
        0 => vec![Shape::Circle {
            radius: rng.random_range(0.5..40.0),
        }],
        1 => T_PARTS.iter().map(|p| Shape::Polygon(p.to_vec())).collect(),
        2 => {
            let (w, h) = (rng.random_range(1.0..300.0), rng.random_range(1.0..60.0));
            vec![Shape::Polygon(vec![[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])]
        }
        _ => {
            let pts = (0..rng.random_range(3..9))
                .map(|_| [rng.random_range(-40.0..40.0), rng.random_range(-40.0..40.0)])
                .collect();
            let mut hull = hull_of(pts);
            if rng.random_bool(0.5) {
                hull.reverse();
            }
            vec![Shape::Polygon(hull)]
        }
    };
    Item {
        id,
        shapes,
        pose,
        color: [rng.random(), rng.random(), rng.random()],
        height: if rng.random_bool(0.3) { 0.0 } else { 20.0 },
    }
}

#[test]
fn raster_matches_the_per_pixel_definition() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let cams = [
        Camera::top(96, 96),
        Camera::top(40, 64),
        Camera {
            center: [180.0, 300.0],
            span: 150.0,
            width: 48,
            height: 30,
        },
    ];
    let (mut compared, mut partial) = (0, 0);
    for trial in 0..60 {
        let items = (0..rng.random_range(1..7))
            .map(|k| random_item(&mut rng, k as u8 + 1))
            .collect();
        let scene = Scene {
            floor: [rng.random(), rng.random(), rng.random()],
            items,
            light: None,
            intensity: rng.random_range(0.5..1.5),
        };
        let cam = cams[trial % cams.len()];
        let frame = render(&scene, &cam);
        let (rgb, ids, tie) = reference(&scene, &cam);
        for k in 0..cam.width * cam.height {
            let got = &frame.rgb.data[3 * k..3 * k + 3];
            for c in 0..3 {
                let err = (got[c] as f64 - rgb[k][c]).abs();
                assert!(
                    err <= 2.0,
                    "trial {trial} pixel {k}: {got:?} vs {:?}",
                    rgb[k]
                );
            }
            if tie[k] > 1e-6 {
                assert_eq!(frame.ids[k], ids[k], "trial {trial} pixel {k}");
            }
            compared += 1;
            partial += usize::from(tie[k] < 0.5);
        }
    }
    assert!(
        partial > 1000,
        "{partial} anti-aliased pixels of {compared}"
    );
}

#[test]
fn shadows_match_the_hull_of_base_and_projected_top() {
    let light = Light {
        position: [90.0, 120.0, 380.0],
        shadow: 0.5,
    };
    let items = vec![
        t_item(1, Pose::new(260.0, 250.0, 0.9), [250, 240, 230], 60.0),
        Item {
            id: 2,
            shapes: vec![Shape::Polygon(vec![
                [-30.0, -10.0],
                [30.0, -10.0],
                [30.0, 10.0],
                [-30.0, 10.0],
            ])],
            pose: Pose::new(330.0, 150.0, -0.4),
            color: [250, 250, 250],
            height: 90.0,
        },
        Item {
            id: 3,
            shapes: vec![Shape::Circle { radius: 15.0 }],
            pose: Pose::new(200.0, 380.0, 0.0),
            color: [250, 250, 250],
            height: 45.0,
        },
        // Under the light's foot: its shadow surrounds it.
        Item {
            id: 4,
            shapes: vec![Shape::Polygon(vec![
                [-20.0, -20.0],
                [20.0, -20.0],
                [0.0, 25.0],
            ])],
            pose: Pose::new(95.0, 118.0, 0.3),
            color: [250, 250, 250],
            height: 30.0,
        },
    ];
    let cam = Camera::top(192, 192);
    let s = Scene {
        floor: [200, 200, 200],
        items,
        light: Some(light.clone()),
        intensity: 1.0,
    };
    let frame = render(&s, &cam);
    let [lx, ly, lz] = light.position;
    // One hull per shape, in pixels; disks as fine polygons.
    let mut hulls = Vec::new();
    for item in &s.items {
        let f = lz / (lz - item.height);
        for shape in &item.shapes {
            let base: Vec<Vec2> = match shape {
                Shape::Polygon(vs) => vs.iter().map(|&v| item.pose.apply(v)).collect(),
                Shape::Circle { radius } => (0..256)
                    .map(|k| {
                        let t = k as f64 * std::f64::consts::TAU / 256.0;
                        [
                            item.pose.x + radius * t.cos(),
                            item.pose.y + radius * t.sin(),
                        ]
                    })
                    .collect(),
            };
            let top = base
                .iter()
                .map(|p| [lx + (p[0] - lx) * f, ly + (p[1] - ly) * f]);
            let all: Vec<Vec2> = base.iter().copied().chain(top).collect();
            hulls.push(
                hull_of(all)
                    .iter()
                    .map(|&p| cam.world_to_pixel(p))
                    .collect::<Vec<_>>(),
            );
        }
    }
    let (mut lit_px, mut dark_px) = (0, 0);
    for k in 0..192 * 192 {
        let q = centre(k / 192, k % 192);
        let near_item = s.items.iter().any(|it| {
            it.shapes
                .iter()
                .any(|sh| shape_distance(sh, &it.pose, &cam, q) > -1.0)
        });
        let d: Vec<f64> = hulls.iter().map(|h| inside_margin(h, q)).collect();
        if near_item || d.iter().any(|x| x.abs() < 1.0) {
            continue;
        }
        assert_eq!(frame.ids[k], 0);
        let got = frame.rgb.data[3 * k];
        if d.iter().any(|&x| x > 0.0) {
            assert!((got as i32 - 100).abs() <= 1, "pixel {k} in shadow: {got}");
            dark_px += 1;
        } else {
            assert_eq!(got, 200, "pixel {k} out of shadow");
            lit_px += 1;
        }
    }
    assert!(
        dark_px > 500 && lit_px > 10_000,
        "{dark_px} shaded, {lit_px} lit"
    );
}

#[test]
fn run_length_counts_leading_equal_bytes() {
    let ids: Vec<u8> = (0..200)
        .map(|k| [3u8, 3, 3, 7, 0, 0][k % 6] + (k / 37) as u8)
        .collect();
    for start in 0..ids.len() {
        let naive = ids[start..]
            .iter()
            .take_while(|&&x| x == ids[start])
            .count();
        assert_eq!(run_length(&ids[start..]), naive, "from {start}");
    }
    assert_eq!(run_length(&[5; 19]), 19);
}

#[test]
fn silhouette_hull_is_the_convex_hull() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    for trial in 0..500 {
        let pts = (0..rng.random_range(3..12))
            .map(|_| [rng.random_range(-50.0..50.0), rng.random_range(-50.0..50.0)])
            .collect();
        let mut base = hull_of(pts);
        if base.len() < 3 {
            continue;
        }
        if rng.random_bool(0.5) {
            base.reverse();
        }
        let projection = Projection {
            // Sometimes above the shape, sometimes far away.
            foot: [
                rng.random_range(-150.0..150.0),
                rng.random_range(-150.0..150.0),
            ],
            f: rng.random_range(1.01..3.0),
            sign: signed_area(&base).signum(),
        };
        let mut hull = Vec::new();
        projection.hull(&base, &mut hull);
        let all = base
            .iter()
            .copied()
            .chain(base.iter().map(|&p| projection.top(p)));
        let want = hull_of(all.collect());
        let (a, b) = (signed_area(&hull).abs(), signed_area(&want).abs());
        assert!((a - b).abs() < 1e-9 * b, "trial {trial}: area {a} vs {b}");
        if signed_area(&hull) < 0.0 {
            hull.reverse();
        }
        for p in want {
            assert!(
                inside_margin(&hull, p) > -1e-9,
                "trial {trial}: {p:?} outside"
            );
        }
    }
}
