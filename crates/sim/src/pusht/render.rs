//! Software renderer of PushT scenes: anti-aliased RGB, per-pixel instance ids, point-light
//! shadows and exact optical flow from the rigid motions.
//!
//! The renderer runs inside every physics step, so it is built for small images and few items:
//! each shape is turned once into edge lines in pixel space, and only the rows and column spans
//! its anti-aliasing band can reach are visited. Pixels fully inside a shape are filled as a
//! span; only the boundary band evaluates the signed distance. Nothing is allocated per call of
//! [`render_into`] once a [`Frame`] has the camera's size.

use super::geometry::{Pose, Vec2, signed_area};
use manirep_data::Image;
use serde::{Deserialize, Serialize};
use std::cmp::Ordering;

mod draw;
mod raster;
#[cfg(test)]
mod tests;

use draw::*;
use raster::*;

/// The outline of one rigid part of an item, in the item's body frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Shape {
    /// A convex polygon, body-local vertices in either orientation. Non-convex outlines must be
    /// split into convex parts (as the T is) because coverage comes from the minimum of the
    /// edge distances, which only describes a convex region.
    Polygon(Vec<Vec2>),
    /// A disk centred on the body origin.
    Circle {
        /// Radius, world units.
        radius: f64,
    },
}

/// One object of the scene: what it looks like, where it is and how tall it is.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Item {
    /// Instance id written to [`Frame::ids`]; 0 is reserved for the floor. Flow matches items of
    /// two scenes by this id, so it must stay the same for an object across time.
    pub id: u8,
    /// The item's parts. They are meant to tile the item (meeting at most along edges, like the
    /// T's bar and stem): their coverages add up, so a shared edge leaves no visible seam.
    pub shapes: Vec<Shape>,
    /// Pose of the body frame in the world.
    pub pose: Pose,
    /// Colour before [`Scene::intensity`].
    pub color: [u8; 3],
    /// Height above the floor, world units. An item of height 0 (or less) is painted on the
    /// floor, like the goal: it casts no shadow, receives shadows, and is drawn before every
    /// raised item.
    pub height: f64,
}

/// A point light that makes raised items cast shadows on the floor.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Light {
    /// World x, y and height z. Items at least as tall as z cast no shadow (it would be
    /// unbounded).
    pub position: [f64; 3],
    /// How much a shadow darkens the floor: colour times (1 - shadow); 0..1.
    pub shadow: f32,
}

/// Everything a frame shows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    /// Floor colour before intensity.
    pub floor: [u8; 3],
    /// Items back to front. Items on the floor (height <= 0) are drawn first, then the raised
    /// ones, each group in this order; with flat items listed first this is the plain order.
    pub items: Vec<Item>,
    /// Shadow-casting light, if any.
    pub light: Option<Light>,
    /// Global brightness: every colour (floor, items) is multiplied by it and clamped to 255,
    /// so lighting can be randomised without touching the item colours.
    pub intensity: f32,
}

/// An orthographic camera looking straight down at the floor, axis-aligned with the world
/// (x to the right, y down the image). It translates and zooms but never rotates, which is all
/// the top and wrist views need.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// World point at the image centre.
    pub center: Vec2,
    /// World units across the image width; the vertical span is `span * height / width`, so
    /// pixels are square.
    pub span: f64,
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
}

impl Camera {
    /// The whole 512 x 512 arena across the image width, centred on the arena.
    pub fn top(width: usize, height: usize) -> Self {
        Self {
            center: [256.0, 256.0],
            span: 512.0,
            width,
            height,
        }
    }

    /// Pixels per world unit.
    pub fn scale(&self) -> f64 {
        self.width as f64 / self.span
    }

    /// Continuous pixel coordinates (u = column, v = row) of a world point. Pixel (row i,
    /// column j) covers [j, j + 1) x [i, i + 1), its centre is (j + 0.5, i + 0.5).
    pub fn world_to_pixel(&self, p: Vec2) -> Vec2 {
        let k = self.scale();
        [
            (p[0] - self.center[0]) * k + self.width as f64 / 2.0,
            (p[1] - self.center[1]) * k + self.height as f64 / 2.0,
        ]
    }

    /// World point seen at continuous pixel coordinates `q` (inverse of
    /// [`Camera::world_to_pixel`]).
    pub fn pixel_to_world(&self, q: Vec2) -> Vec2 {
        let k = self.scale();
        [
            (q[0] - self.width as f64 / 2.0) / k + self.center[0],
            (q[1] - self.height as f64 / 2.0) / k + self.center[1],
        ]
    }

    /// The homogeneous world -> pixel matrix, for consumers that warp or project themselves
    /// (for instance to relate two cameras).
    pub fn matrix(&self) -> [[f64; 3]; 3] {
        let k = self.scale();
        [
            [k, 0.0, self.width as f64 / 2.0 - self.center[0] * k],
            [0.0, k, self.height as f64 / 2.0 - self.center[1] * k],
            [0.0, 0.0, 1.0],
        ]
    }

    fn affine(&self) -> Affine {
        let m = self.matrix();
        Affine([m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2]])
    }
}

/// A rendered image with its instance-id map, plus the scratch space that lets
/// [`render_into`] run without allocating.
#[derive(Clone, Debug)]
pub struct Frame {
    /// The colour image.
    pub rgb: Image,
    /// Per pixel (row-major, `height * width`), the id of the top-most item whose shape contains
    /// the pixel centre; 0 is the floor. Shadows never appear here. This is the segmentation a
    /// representation can be supervised with, and the input of [`flow`].
    pub ids: Vec<u8>,
    scratch: Scratch,
}

#[derive(Clone, Debug, Default)]
struct Scratch {
    /// Vertices of the shape being drawn, pixel space.
    points: Vec<Vec2>,
    /// Outline of the shadow piece being drawn, pixel space.
    outline: Vec<Vec2>,
    /// Edge lines of the polygon being drawn.
    edges: Vec<Edge>,
    /// Coverage of multi-part items and of shadows.
    mask: Mask,
}

impl Frame {
    /// A black frame of the given size (rows, columns, as [`Image::new`]).
    pub fn new(height: usize, width: usize) -> Self {
        Self {
            rgb: Image::new(height, width),
            ids: vec![0; height * width],
            scratch: Scratch::default(),
        }
    }

    fn fit(&mut self, height: usize, width: usize) {
        if self.rgb.height != height
            || self.rgb.width != width
            || self.ids.len() != height * width
            || self.rgb.data.len() != height * width * 3
        {
            *self = Self::new(height, width);
        }
        if self.scratch.mask.values.len() != height * width {
            self.scratch.mask.reset(height * width);
        }
    }
}

/// Render `scene` through `camera` into a new frame (see [`render_into`]).
pub fn render(scene: &Scene, camera: &Camera) -> Frame {
    let mut frame = Frame::new(camera.height, camera.width);
    render_into(scene, camera, &mut frame);
    frame
}

/// Render `scene` through `camera` into `frame`, reusing its buffers (they are reallocated only
/// when the camera's size differs from the frame's).
///
/// Order: floor, items on the floor, shadows of the raised items (darkening what is drawn so
/// far), raised items. Every item is blended over what is below with its anti-aliased
/// coverage, clamp(0.5 + d, 0, 1) for the signed distance d in pixels of the pixel centre to
/// a shape's outline (summed over the item's parts, capped at 1), and owns the ids of the pixel
/// centres strictly inside it (d > 0).
pub fn render_into(scene: &Scene, camera: &Camera, frame: &mut Frame) {
    let (w, h) = (camera.width, camera.height);
    frame.fit(h, w);
    let Frame { rgb, ids, scratch } = frame;
    let rgb = &mut rgb.data[..];
    let Scratch {
        points,
        outline,
        edges,
        mask,
    } = scratch;

    fill_pattern(rgb, lit(scene.floor, scene.intensity));
    ids.fill(0);
    let grid = Grid { w, h };

    // Items on the floor, then the shadows of the raised items over them, then those items.
    for raised_pass in [false, true] {
        if raised_pass && let Some(light) = &scene.light {
            let strength = light.shadow.clamp(0.0, 1.0);
            if strength > 0.0 {
                let mut sink = ShadowSum { mask, w };
                for item in scene.items.iter().filter(|item| raised(item)) {
                    let place = Placement::new(&item.pose, camera);
                    for shape in &item.shapes {
                        let caster = Caster {
                            place: &place,
                            height: item.height,
                            light,
                            camera,
                        };
                        cast_shadow(shape, &caster, grid, points, outline, edges, &mut sink);
                    }
                }
                // Most shadow pixels are fully inside: reuse the factor while the value repeats.
                let mut last = (1.0, 256);
                mask.drain(|k, m| {
                    if m != last.0 {
                        last = (m, weight(1.0 - strength * m.min(1.0)));
                    }
                    let f = last.1;
                    for c in &mut rgb[3 * k..3 * k + 3] {
                        *c = ((*c as u32 * f + 128) >> 8) as u8;
                    }
                });
            }
        }
        for item in scene
            .items
            .iter()
            .filter(|item| raised(item) == raised_pass)
        {
            draw_item(
                item,
                camera,
                grid,
                scene.intensity,
                rgb,
                ids,
                points,
                edges,
                mask,
            );
        }
    }
}

/// Forward optical flow from the frame of (`prev`, `prev_cam`) to the frame of (`next`,
/// `next_cam`), `height * width * 2` values (du, dv) in pixels, interleaved, row-major.
///
/// Exact from the rigid motions rather than estimated: the world point seen at each pixel
/// centre of the previous frame (according to `prev_ids`, the previous frame's [`Frame::ids`])
/// moves with its item, matched across the scenes by id, and is projected with the next camera.
/// Floor points, ids missing from either scene and items that did not move stay put in the
/// world, but still flow when the camera moves. Ids are meant to be unique; if one repeats,
/// the first item carrying it in each scene defines the motion.
pub fn flow(
    prev: &Scene,
    next: &Scene,
    prev_cam: &Camera,
    next_cam: &Camera,
    prev_ids: &[u8],
) -> Vec<f32> {
    let mut out = vec![0.0; prev_ids.len() * 2];
    flow_into(prev, next, prev_cam, next_cam, prev_ids, &mut out);
    out
}

/// [`flow`] into a caller-owned buffer of `prev_cam.height * prev_cam.width * 2` values, for
/// loops that must not allocate.
pub fn flow_into(
    prev: &Scene,
    next: &Scene,
    prev_cam: &Camera,
    next_cam: &Camera,
    prev_ids: &[u8],
    out: &mut [f32],
) {
    let (w, h) = (prev_cam.width, prev_cam.height);
    assert_eq!(
        prev_ids.len(),
        w * h,
        "prev_ids must be the previous camera's size"
    );
    assert_eq!(
        out.len(),
        2 * w * h,
        "flow buffer must hold two values per pixel"
    );

    // Every pixel of one id moves by the same affine map, pixel -> world -> world -> pixel.
    let unproject = prev_cam.affine().inverse();
    let project = next_cam.affine();
    let still = project.then_after(&unproject);
    let mut maps = [still; 256];
    let mut next_pose: [Option<Pose>; 256] = [None; 256];
    for item in next.items.iter().rev() {
        next_pose[item.id as usize] = Some(item.pose);
    }
    let mut seen = [false; 256];
    seen[0] = true;
    for item in &prev.items {
        let id = item.id as usize;
        if std::mem::replace(&mut seen[id], true) {
            continue;
        }
        if let Some(to) = next_pose[id] {
            let motion = Affine::pose(&to).then_after(&Affine::pose(&item.pose).inverse());
            maps[id] = project.then_after(&motion.then_after(&unproject));
        }
    }

    for (i, (ids, out)) in prev_ids
        .chunks_exact(w.max(1))
        .zip(out.chunks_exact_mut(2 * w.max(1)))
        .enumerate()
    {
        let v = fidx(i) + 0.5;
        // Along a run of one id the flow M q - q is linear in the column: base + slope * j.
        let mut j = 0;
        while j < w {
            let id = ids[j];
            let end = j + run_length(&ids[j..]);
            let m = &maps[id as usize].0;
            let (su, sv) = (m[0] - 1.0, m[3]);
            // Offsets from the run's first column keep the f32 products small and exact in
            // the common translation-only case (zero slopes).
            let bu = (su * (fidx(j) + 0.5) + m[1] * v + m[2]) as f32;
            let bv = (sv * (fidx(j) + 0.5) + (m[4] - 1.0) * v + m[5]) as f32;
            let (su, sv) = (su as f32, sv as f32);
            // Four pixels at a time as two 4-wide operations: value = first + slope * x,
            // with x a multiple of 4 (i32 converts to f32 in one instruction).
            let first = [
                bu,
                bv,
                bu + su,
                bv + sv,
                bu + 2.0 * su,
                bv + 2.0 * sv,
                bu + 3.0 * su,
                bv + 3.0 * sv,
            ];
            let slope = [su, sv, su, sv, su, sv, su, sv];
            let mut chunks = out[2 * j..2 * end].chunks_exact_mut(8);
            for (n, c) in (&mut chunks).enumerate() {
                let x = (4 * n) as i32 as f32;
                for ((o, f), s) in c.iter_mut().zip(&first).zip(&slope) {
                    *o = f + s * x;
                }
            }
            let x = (4 * ((end - j) / 4)) as i32 as f32;
            for ((o, f), s) in chunks.into_remainder().iter_mut().zip(&first).zip(&slope) {
                *o = f + s * x;
            }
            j = end;
        }
    }
}

/// How many leading bytes of a non-empty slice equal its first, eight at a time.
fn run_length(ids: &[u8]) -> usize {
    let splat = u64::from_le_bytes([ids[0]; 8]);
    let mut n = 0;
    for chunk in ids.chunks_exact(8) {
        let diff = u64::from_le_bytes(chunk.try_into().expect("8 bytes")) ^ splat;
        if diff != 0 {
            return n + diff.trailing_zeros() as usize / 8;
        }
        n += 8;
    }
    n + ids[n..].iter().take_while(|&&x| x == ids[0]).count()
}
