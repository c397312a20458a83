//! Keypoints (Algorithm 2): transitions of the gripper trace, projection to each camera, the regression target.

/// A threshold for a gripper trace that is a 0/1 flag (PushT's `agent_contact`): any value
/// strictly between 0 and 1 finds the same transitions.
pub const CONTACT_EPSILON: f64 = 0.5;

/// Algorithm 2's transition indices, exactly as its pseudo-code reads. `trace[t]` is the
/// gripper state `(q1, q2)` of frame `t`.
///
/// For `j = 1 ..= |D| - 1`: a change of either component by strictly more than `epsilon`
/// from frame `j - 1` raises a flag; while the flag is up and `j` is not the last frame, `j`
/// is a keypoint if both components differ from frame `j + 1` by strictly less than
/// `epsilon`, which lowers the flag. So a transition is reported at the first frame after it
/// that is stable, and a transition at the very last frame yields nothing. With
/// `epsilon = 0` the stability test never holds: no keypoints.
pub fn transition_indices(trace: &[[f64; 2]], epsilon: f64) -> Vec<usize> {
    let n = trace.len();
    let mut indices = Vec::new();
    let mut changed = false;
    for j in 1..n {
        let (prev, cur) = (trace[j - 1], trace[j]);
        if (cur[0] - prev[0]).abs() > epsilon || (cur[1] - prev[1]).abs() > epsilon {
            changed = true;
        }
        if changed && j < n - 1 {
            let next = trace[j + 1];
            if (cur[0] - next[0]).abs() < epsilon && (cur[1] - next[1]).abs() < epsilon {
                indices.push(j);
                changed = false;
            }
        }
    }
    indices
}

pub(super) fn mat_vec<const C: usize>(m: &[[f64; C]; 3], x: &[f64; C]) -> [f64; 3] {
    m.map(|row| row.iter().zip(x).map(|(a, b)| a * b).sum())
}

/// Pinhole projection of world points: `x_cam = T [x; 1]` with `extrinsic` = `T_cam<-world`
/// (3 x 4), then `z [u v 1]^T = K x_cam` with `intrinsic` = `K` (3 x 3): `(u, v)` is `K x_cam`
/// divided by its third component. A point on the camera plane (third component 0) gives
/// non-finite coordinates.
pub fn project(
    points_world: &[[f64; 3]],
    extrinsic: &[[f64; 4]; 3],
    intrinsic: &[[f64; 3]; 3],
) -> Vec<[f64; 2]> {
    points_world
        .iter()
        .map(|p| {
            let cam = mat_vec(extrinsic, &[p[0], p[1], p[2], 1.0]);
            let q = mat_vec(intrinsic, &cam);
            [q[0] / q[2], q[1] / q[2]]
        })
        .collect()
}

/// A 2-D orthographic camera (a world -> pixel matrix over floor points `(x, y, 1)`, such as
/// PushT's `task_info.cameras.<cam>.world_to_pixel`) as the (extrinsic, intrinsic) pair of
/// [`project`]: the extrinsic maps world `(x, y, z)` to camera `(x, y, 1)` (it drops the
/// height, which an orthographic view from above does not see) and `K = world_to_pixel`, so
/// `project` gives `world_to_pixel * (x, y, 1)`, the camera's own pixel coordinates.
pub fn orthographic(world_to_pixel: [[f64; 3]; 3]) -> ([[f64; 4]; 3], [[f64; 3]; 3]) {
    let extrinsic = [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    (extrinsic, world_to_pixel)
}

/// The world -> pixel matrix of an axis-aligned orthographic camera looking down at the
/// floor, as PushT's cameras are built: `width / span` pixels per world unit, world point
/// `center` at the image centre `(width / 2, height / 2)`. For PushT's top camera (centre
/// (256, 256), span 512) it is the store's `world_to_pixel`; for the agent-following wrist
/// camera it is the camera of one frame, with `center` the agent's position in that frame.
pub fn world_to_pixel(center: [f64; 2], span: f64, width: usize, height: usize) -> [[f64; 3]; 3] {
    let k = width as f64 / span;
    [
        [k, 0.0, width as f64 / 2.0 - center[0] * k],
        [0.0, k, height as f64 / 2.0 - center[1] * k],
        [0.0, 0.0, 1.0],
    ]
}

/// The keypoint regression target: the first four of `pixels` as a 4 x 2 row-major array
/// `(u, v)` (zeros after the last one present), and per row 1 where a keypoint is present
/// (0 for missing or non-finite ones, whose row stays zero).
pub fn keypoint_target(pixels: &[[f64; 2]]) -> ([f32; 8], [f32; 4]) {
    let mut target = [0.0; 8];
    let mut valid = [0.0; 4];
    for (k, p) in pixels.iter().take(4).enumerate() {
        if p[0].is_finite() && p[1].is_finite() {
            target[2 * k] = p[0] as f32;
            target[2 * k + 1] = p[1] as f32;
            valid[k] = 1.0;
        }
    }
    (target, valid)
}
