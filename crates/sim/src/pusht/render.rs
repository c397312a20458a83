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

    let flat = scene.items.iter().filter(|item| !raised(item));
    for item in flat {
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
    if let Some(light) = &scene.light {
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
    for item in scene.items.iter().filter(|item| raised(item)) {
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

/// A 2-D affine map [a b c; d e f] acting on column vectors (x, y, 1).
#[derive(Clone, Copy, Debug)]
struct Affine([f64; 6]);

impl Affine {
    fn pose(p: &Pose) -> Self {
        let (s, c) = p.angle.sin_cos();
        Self([c, -s, p.x, s, c, p.y])
    }

    fn apply(&self, p: Vec2) -> Vec2 {
        let [a, b, c, d, e, f] = self.0;
        [a * p[0] + b * p[1] + c, d * p[0] + e * p[1] + f]
    }

    /// `self` applied after `inner`.
    fn then_after(&self, inner: &Affine) -> Affine {
        let [a, b, c, d, e, f] = self.0;
        let [p, q, r, s, t, u] = inner.0;
        Affine([
            a * p + b * s,
            a * q + b * t,
            a * r + b * u + c,
            d * p + e * s,
            d * q + e * t,
            d * r + e * u + f,
        ])
    }

    fn inverse(&self) -> Affine {
        let [a, b, c, d, e, f] = self.0;
        let det = a * e - b * d;
        let (ia, ib, id, ie) = (e / det, -b / det, -d / det, a / det);
        Affine([ia, ib, -(ia * c + ib * f), id, ie, -(id * c + ie * f)])
    }
}

/// Whether an item stands above the floor (casts shadows, is drawn after the flat items).
fn raised(item: &Item) -> bool {
    item.height > 0.0
}

/// Image size, passed around together.
#[derive(Clone, Copy)]
struct Grid {
    w: usize,
    h: usize,
}

/// A line a * u + b * v + c = 0 in pixel space with (a, b) the unit normal pointing into the
/// polygon, so that the expression is the signed distance in pixels (positive inside).
#[derive(Clone, Copy, Debug)]
struct Edge {
    a: f64,
    b: f64,
    c: f64,
    /// 1 / a, or 0 for an edge parallel to the rows (whose a is treated as 0).
    inv_a: f64,
}

/// The smaller of two values (a plain comparison: one instruction, unlike the NaN-aware
/// `f64::min`; NaN shapes are rejected per row anyway).
fn min(a: f64, b: f64) -> f64 {
    if a < b { a } else { b }
}

/// The larger of two values, see [`min`].
fn max(a: f64, b: f64) -> f64 {
    if a > b { a } else { b }
}

/// |a| below which an edge counts as parallel to the rows.
const FLAT: f64 = 1e-12;

/// Bounding box [u0, u1] x [v0, v1] (pixel space) of where a shape's coverage is positive:
/// the shape grown by its half-pixel anti-aliasing band.
#[derive(Clone, Copy, Debug)]
struct Extent {
    u0: f64,
    u1: f64,
    v0: f64,
    v1: f64,
}

/// Where a shape covers pixels: its extent, per-row spans and the signed distance.
trait Cover {
    /// Bounds of the pixels with positive coverage.
    fn extent(&self) -> Extent;
    /// What row centre `v` sees of the shape.
    fn spans(&self, v: f64) -> RowSpans;
    /// Signed distance at (u, v), given the row's `flat` value from [`Cover::spans`].
    fn distance(&self, u: f64, v: f64, flat: f64) -> f64;
    /// The same, left of the row's plateau, where lines bounding the shape on the right
    /// exceed 0.5 and cannot matter.
    fn distance_left(&self, u: f64, v: f64, flat: f64) -> f64 {
        self.distance(u, v, flat)
    }
    /// The same, right of the plateau.
    fn distance_right(&self, u: f64, v: f64, flat: f64) -> f64 {
        self.distance(u, v, flat)
    }
    /// Whether every line bounding the rows' ends is vertical, so that rows differ only
    /// through the row-parallel lines (see [`RowMemo`]).
    fn columns_fixed(&self) -> bool {
        false
    }
    /// The `flat` value of [`Cover::spans`] alone.
    fn flat(&self, _v: f64) -> f64 {
        f64::INFINITY
    }
}

/// One recorded row of a shape with fixed columns. Where the row-parallel lines are at least
/// 0.5 inside, such a row's coverage no longer depends on the row, so tall axis-aligned shapes
/// (the side walls) compute one row and replay it.
struct RowMemo {
    valid: bool,
    overflow: bool,
    len: usize,
    pixels: [(usize, f32, bool); 8],
    span: (usize, usize),
}

impl RowMemo {
    fn new() -> Self {
        Self {
            valid: false,
            overflow: false,
            len: 0,
            pixels: [(0, 0.0, false); 8],
            span: (0, 0),
        }
    }

    fn record(&mut self, j: usize, coverage: f32, inside: bool) {
        if self.len < self.pixels.len() {
            self.pixels[self.len] = (j, coverage, inside);
            self.len += 1;
        } else {
            self.overflow = true;
        }
    }

    fn replay<S: Sink>(&self, i: usize, sink: &mut S) {
        for &(j, coverage, inside) in &self.pixels[..self.len] {
            sink.pixel(i, j, coverage, inside);
        }
        if self.span.0 < self.span.1 {
            sink.span(i, self.span.0, self.span.1, 1.0, true);
        }
    }
}

/// One row of a shape. The distance is the minimum of lines that vary along the row and lines
/// that do not (edges parallel to the rows, whose minimum is `flat`). Where every varying line
/// exceeds 0.5 (the plateau) the distance is min(flat, > 0.5): constant coverage, so thin
/// axis-aligned shapes like walls and their shadows cost a span, not a per-pixel evaluation.
#[derive(Clone, Copy)]
struct RowSpans {
    /// Open u-interval where every varying line exceeds -0.5 (coverage may be positive).
    lo: f64,
    hi: f64,
    /// Open u-interval where every varying line exceeds 0.5.
    plateau_lo: f64,
    plateau_hi: f64,
    /// Minimum of the row-parallel lines at this row (infinite when there are none).
    flat: f64,
}

/// A convex polygon's edge lines, split by which side of a row they bound: `left` lines have
/// a > 0 (they bound u from below), `right` lines a < 0, `flat` lines are parallel to the rows.
struct PixelPolygon<'a> {
    left: &'a [Edge],
    right: &'a [Edge],
    flat: &'a [Edge],
    extent: Extent,
}

/// Minimum of the edge lines at (u, v), starting from `init`.
#[inline]
fn min_lines(edges: &[Edge], u: f64, v: f64, init: f64) -> f64 {
    edges
        .iter()
        .fold(init, |d, e| min(d, e.a * u + e.b * v + e.c))
}

impl Cover for PixelPolygon<'_> {
    fn extent(&self) -> Extent {
        self.extent
    }

    #[inline]
    fn spans(&self, v: f64) -> RowSpans {
        let inf = f64::INFINITY;
        let mut s = RowSpans {
            lo: -inf,
            hi: inf,
            plateau_lo: -inf,
            plateau_hi: inf,
            flat: inf,
        };
        // a * u + r > t  <=>  u > (t - r) / a for a > 0, u < (t - r) / a for a < 0.
        for e in self.left {
            let r = e.b * v + e.c;
            s.lo = max(s.lo, (-0.5 - r) * e.inv_a);
            s.plateau_lo = max(s.plateau_lo, (0.5 - r) * e.inv_a);
        }
        for e in self.right {
            let r = e.b * v + e.c;
            s.hi = min(s.hi, (-0.5 - r) * e.inv_a);
            s.plateau_hi = min(s.plateau_hi, (0.5 - r) * e.inv_a);
        }
        for e in self.flat {
            s.flat = min(s.flat, e.b * v + e.c);
        }
        s
    }

    #[inline]
    fn distance(&self, u: f64, v: f64, flat: f64) -> f64 {
        min_lines(self.right, u, v, min_lines(self.left, u, v, flat))
    }

    #[inline]
    fn distance_left(&self, u: f64, v: f64, flat: f64) -> f64 {
        min_lines(self.left, u, v, flat)
    }

    #[inline]
    fn distance_right(&self, u: f64, v: f64, flat: f64) -> f64 {
        min_lines(self.right, u, v, flat)
    }

    fn columns_fixed(&self) -> bool {
        self.left.iter().chain(self.right).all(|e| e.b == 0.0)
    }

    #[inline]
    fn flat(&self, v: f64) -> f64 {
        self.flat
            .iter()
            .fold(f64::INFINITY, |m, e| min(m, e.b * v + e.c))
    }
}

struct PixelCircle {
    cu: f64,
    cv: f64,
    r: f64,
}

impl Cover for PixelCircle {
    fn extent(&self) -> Extent {
        let reach = self.r + 0.5;
        Extent {
            u0: self.cu - reach,
            u1: self.cu + reach,
            v0: self.cv - reach,
            v1: self.cv + reach,
        }
    }

    fn spans(&self, v: f64) -> RowSpans {
        let dv2 = (v - self.cv) * (v - self.cv);
        let half = |radius: f64| {
            if radius > 0.0 {
                (radius * radius - dv2).max(0.0).sqrt()
            } else {
                0.0
            }
        };
        let (outer, inner) = (half(self.r + 0.5), half(self.r - 0.5));
        RowSpans {
            lo: self.cu - outer,
            hi: self.cu + outer,
            plateau_lo: self.cu - inner,
            plateau_hi: self.cu + inner,
            flat: f64::INFINITY,
        }
    }

    #[inline]
    fn distance(&self, u: f64, v: f64, _flat: f64) -> f64 {
        let (du, dv) = (u - self.cu, v - self.cv);
        self.r - (du * du + dv * dv).sqrt()
    }
}

/// Receives a shape's coverage on row `i`: spans of pixels sharing one coverage (1 or less),
/// and single boundary pixels. `inside` says whether the pixel centre is inside the shape.
trait Sink {
    fn span(&mut self, i: usize, j0: usize, j1: usize, coverage: f32, inside: bool);
    fn pixel(&mut self, i: usize, j: usize, coverage: f32, inside: bool);
}

// Pixel indices go through i64 on their way to and from f64: on baseline x86-64 (SSE2 only)
// that is one instruction each way, where usize takes a multi-instruction unsigned sequence,
// and `floor` / `ceil` are library calls.

/// A pixel index as f64.
#[inline]
fn fidx(i: usize) -> f64 {
    i as i64 as f64
}

/// floor(x) clamped to 0..=n (by truncation of the clamped value).
#[inline]
fn floor_index(x: f64, n: usize) -> usize {
    x.clamp(0.0, fidx(n)) as i64 as usize
}

/// ceil(x) clamped to 0..=n.
#[inline]
fn ceil_index(x: f64, n: usize) -> usize {
    let c = x.clamp(0.0, fidx(n));
    let t = c as i64;
    (t + i64::from((t as f64) < c)) as usize
}

/// Visit every pixel of `shape` with non-zero coverage, clipped to the image.
fn raster<C: Cover, S: Sink>(shape: &C, grid: Grid, sink: &mut S) {
    const SLACK: f64 = 1e-9;
    let Grid { w, h } = grid;
    // Rows and columns whose centres lie strictly inside the extent (up to the slack, which
    // only drops coverages below 1e-9); a shape outside the image costs nothing.
    let e = shape.extent();
    let (i0, i1) = (
        ceil_index(e.v0 - 0.5 + SLACK, h),
        floor_index(e.v1 + 0.5 - SLACK, h),
    );
    let (c0, c1) = (
        ceil_index(e.u0 - 0.5 + SLACK, w),
        floor_index(e.u1 + 0.5 - SLACK, w),
    );
    if c0 >= c1 {
        return;
    }
    let fixed = shape.columns_fixed();
    let mut memo = RowMemo::new();
    for i in i0..i1 {
        let v = fidx(i) + 0.5;
        if memo.valid && shape.flat(v) >= 0.5 {
            memo.replay(i, sink);
            continue;
        }
        let s = shape.spans(v);
        let Some(Ordering::Less) = s.lo.partial_cmp(&s.hi) else {
            continue;
        };
        if s.flat.partial_cmp(&-0.5) != Some(Ordering::Greater) {
            continue;
        }
        // Columns whose centre j + 0.5 lies in (lo, hi): j0 = ceil(lo - 0.5), j1 - 1 =
        // floor(hi - 0.5), widened by the slack; the plateau narrowed by it.
        let j0 = ceil_index(s.lo - 0.5 - SLACK, w).max(c0);
        let j1 = floor_index(s.hi + 0.5 + SLACK, w).min(c1);
        if j0 >= j1 {
            continue;
        }
        let (mut k0, mut k1) = (j1, j1);
        if s.plateau_lo < s.plateau_hi {
            k0 = ceil_index(s.plateau_lo - 0.5 + SLACK, w).clamp(j0, j1);
            k1 = floor_index(s.plateau_hi + 0.5 - SLACK, w).clamp(k0, j1);
            if k0 == k1 {
                (k0, k1) = (j1, j1);
            }
        }
        let record = fixed && s.flat >= 0.5;
        if record {
            memo = RowMemo::new();
        }
        let mut edge = |j: usize, d: f64| {
            if d > -0.5 {
                let (c, inside) = (coverage(d), d > 0.0);
                sink.pixel(i, j, c, inside);
                if record {
                    memo.record(j, c, inside);
                }
            }
        };
        let u = |j: usize| fidx(j) + 0.5;
        if k0 < k1 {
            for j in j0..k0 {
                edge(j, shape.distance_left(u(j), v, s.flat));
            }
            for j in k1..j1 {
                edge(j, shape.distance_right(u(j), v, s.flat));
            }
        } else {
            for j in j0..j1 {
                edge(j, shape.distance(u(j), v, s.flat));
            }
        }
        if k0 < k1 {
            sink.span(i, k0, k1, coverage(s.flat), s.flat > 0.0);
        }
        if record {
            memo.span = (k0, k1);
            memo.valid = !memo.overflow;
        }
    }
}

/// Coverage of a pixel whose centre lies `d` pixels inside the outline (d > -0.5 here), capped
/// at 1.
fn coverage(d: f64) -> f32 {
    let c = (0.5 + d) as f32;
    if c < 1.0 { c } else { 1.0 }
}

/// Coverage as an 8-bit blend weight in 0..=256.
fn weight(coverage: f32) -> u32 {
    (coverage * 256.0 + 0.5) as u32
}

/// Blend `color` over the pixel with weight `a` in 0..=256 (256 replaces it).
fn blend(px: &mut [u8], color: [u8; 3], a: u32) {
    for (p, &c) in px.iter_mut().zip(&color) {
        *p = ((*p as u32 * (256 - a) + c as u32 * a + 128) >> 8) as u8;
    }
}

/// Paints a single-shape item straight into the image.
struct Paint<'a> {
    rgb: &'a mut [u8],
    ids: &'a mut [u8],
    w: usize,
    color: [u8; 3],
    id: u8,
}

impl Sink for Paint<'_> {
    #[inline]
    fn span(&mut self, i: usize, j0: usize, j1: usize, coverage: f32, inside: bool) {
        let (a, b) = (i * self.w + j0, i * self.w + j1);
        // Spans are short: plain loops beat memset / memcpy calls.
        let px = self.rgb[3 * a..3 * b].chunks_exact_mut(3);
        let alpha = weight(coverage);
        if alpha >= 256 {
            for (p, id) in px.zip(&mut self.ids[a..b]) {
                p.copy_from_slice(&self.color);
                *id = self.id;
            }
        } else {
            px.for_each(|p| blend(p, self.color, alpha));
            if inside {
                self.ids[a..b].iter_mut().for_each(|id| *id = self.id);
            }
        }
    }

    #[inline]
    fn pixel(&mut self, i: usize, j: usize, coverage: f32, inside: bool) {
        let k = i * self.w + j;
        blend(
            &mut self.rgb[3 * k..3 * k + 3],
            self.color,
            weight(coverage),
        );
        if inside {
            self.ids[k] = self.id;
        }
    }
}

/// Sums the coverage of an item's parts, so parts sharing an edge blend as one outline.
struct CoverageSum<'a> {
    mask: &'a mut Mask,
    ids: &'a mut [u8],
    w: usize,
    id: u8,
}

impl Sink for CoverageSum<'_> {
    #[inline]
    fn span(&mut self, i: usize, j0: usize, j1: usize, coverage: f32, inside: bool) {
        let (a, b) = (i * self.w + j0, i * self.w + j1);
        for m in &mut self.mask.values[a..b] {
            *m += coverage;
        }
        if inside {
            self.ids[a..b].fill(self.id);
        }
        self.mask.touch(a, b);
    }

    #[inline]
    fn pixel(&mut self, i: usize, j: usize, coverage: f32, inside: bool) {
        self.span(i, j, j + 1, coverage, inside);
    }
}

/// Accumulates shadow coverage. The pieces of one shape's shadow tile it, so their coverages
/// add up exactly along shared edges; where different shadows overlap the sum saturates at 1
/// when it is applied, so overlaps are never darker than one shadow.
struct ShadowSum<'a> {
    mask: &'a mut Mask,
    w: usize,
}

impl Sink for ShadowSum<'_> {
    #[inline]
    fn span(&mut self, i: usize, j0: usize, j1: usize, coverage: f32, _inside: bool) {
        let (a, b) = (i * self.w + j0, i * self.w + j1);
        for m in &mut self.mask.values[a..b] {
            *m += coverage;
        }
        self.mask.touch(a, b);
    }

    #[inline]
    fn pixel(&mut self, i: usize, j: usize, coverage: f32, inside: bool) {
        self.span(i, j, j + 1, coverage, inside);
    }
}

/// A per-pixel coverage accumulator that remembers which pixels it touched, so that reading
/// it back (and clearing it) costs only what was drawn. All zero between uses.
#[derive(Clone, Debug, Default)]
struct Mask {
    values: Vec<f32>,
    /// Touched index ranges [a, b); may overlap.
    spans: Vec<(usize, usize)>,
}

impl Mask {
    fn reset(&mut self, n: usize) {
        self.values.clear();
        self.values.resize(n, 0.0);
        self.spans.clear();
    }

    fn touch(&mut self, a: usize, b: usize) {
        match self.spans.last_mut() {
            Some(last) if last.1 == a => last.1 = b,
            _ => self.spans.push((a, b)),
        }
    }

    /// Hand every non-zero value to `f` (with its pixel index) and zero it again.
    fn drain(&mut self, mut f: impl FnMut(usize, f32)) {
        for &(a, b) in &self.spans {
            for (k, m) in self.values[a..b].iter_mut().enumerate() {
                let m = std::mem::take(m);
                if m > 0.0 {
                    f(a + k, m);
                }
            }
        }
        self.spans.clear();
    }
}

/// `color` times the scene intensity, clamped to the byte range.
fn lit(color: [u8; 3], intensity: f32) -> [u8; 3] {
    color.map(|c| (c as f32 * intensity).clamp(0.0, 255.0).round() as u8)
}

/// Fill an RGB buffer with one colour by doubling copies (a handful of memcpys instead of a
/// loop over pixels).
fn fill_pattern(rgb: &mut [u8], color: [u8; 3]) {
    if rgb.len() < 3 {
        return;
    }
    rgb[..3].copy_from_slice(&color);
    let mut filled = 3;
    while filled < rgb.len() {
        let n = filled.min(rgb.len() - filled);
        rgb.copy_within(0..n, filled);
        filled += n;
    }
}

/// Draw one item: straight into the image when it has one shape, through the coverage
/// accumulator when its parts must blend as one outline.
#[allow(clippy::too_many_arguments)]
fn draw_item(
    item: &Item,
    camera: &Camera,
    grid: Grid,
    intensity: f32,
    rgb: &mut [u8],
    ids: &mut [u8],
    points: &mut Vec<Vec2>,
    edges: &mut Vec<Edge>,
    mask: &mut Mask,
) {
    let color = lit(item.color, intensity);
    let place = Placement::new(&item.pose, camera);
    if let [shape] = item.shapes.as_slice() {
        let mut sink = Paint {
            rgb,
            ids,
            w: grid.w,
            color,
            id: item.id,
        };
        raster_shape(shape, &place, grid, points, edges, &mut sink);
        return;
    }
    let mut sink = CoverageSum {
        mask,
        ids,
        w: grid.w,
        id: item.id,
    };
    for shape in &item.shapes {
        raster_shape(shape, &place, grid, points, edges, &mut sink);
    }
    mask.drain(|k, m| {
        let px = &mut rgb[3 * k..3 * k + 3];
        if m >= 1.0 {
            px.copy_from_slice(&color);
        } else {
            blend(px, color, weight(m));
        }
    });
}

/// Where an item lands in the image: its body frame -> pixel map (computed once per item, so
/// vertices cost no trigonometry) and the pixels per world unit.
struct Placement {
    map: Affine,
    scale: f64,
}

impl Placement {
    fn new(pose: &Pose, camera: &Camera) -> Self {
        Self {
            map: camera.affine().then_after(&Affine::pose(pose)),
            scale: camera.scale(),
        }
    }
}

/// Rasterise one shape of a placed item.
fn raster_shape<S: Sink>(
    shape: &Shape,
    place: &Placement,
    grid: Grid,
    points: &mut Vec<Vec2>,
    edges: &mut Vec<Edge>,
    sink: &mut S,
) {
    match shape {
        Shape::Polygon(vertices) => {
            points.clear();
            points.extend(vertices.iter().map(|&p| place.map.apply(p)));
            if let Some(polygon) = polygon_edges(points, edges, false) {
                raster(&polygon, grid, sink);
            }
        }
        Shape::Circle { radius } => {
            let [cu, cv] = place.map.apply([0.0, 0.0]);
            let r = radius * place.scale;
            if r > 0.0 {
                raster(&PixelCircle { cu, cv, r }, grid, sink);
            }
        }
    }
}

/// The convex polygon `pts` (pixel space, either orientation) ready to rasterise: its inward
/// edge lines, stored in `edges` and sorted by the side of a row they bound, and the extent of
/// its anti-aliasing band; `None` for a degenerate polygon.
///
/// With `bevel`, every corner sharper than a right angle also gets a supporting line across
/// its tip. That leaves the polygon and its interior distances unchanged and trims the
/// anti-aliasing band, which the minimum of the edge distances would otherwise stretch into a
/// long spike beyond the tip. Items keep the plain definition; shadow slivers need the trim.
fn polygon_edges<'a>(
    pts: &[Vec2],
    edges: &'a mut Vec<Edge>,
    bevel: bool,
) -> Option<PixelPolygon<'a>> {
    edges.clear();
    let area = signed_area(pts);
    if pts.len() < 3 || area.is_nan() || area.abs() <= 1e-12 {
        return None;
    }
    let sign = area.signum();
    let line = |a: f64, b: f64, p: Vec2| Edge {
        a,
        b,
        c: -(a * p[0] + b * p[1]),
        inv_a: if a.abs() > FLAT { 1.0 / a } else { 0.0 },
    };
    for (p, q) in pts.iter().zip(pts.iter().cycle().skip(1)) {
        let (tu, tv) = (q[0] - p[0], q[1] - p[1]);
        let len = (tu * tu + tv * tv).sqrt();
        if len > 1e-9 {
            edges.push(line(-tv * sign / len, tu * sign / len, *p));
        }
    }
    let n = edges.len();
    if n < 3 {
        return None;
    }
    if bevel {
        // Rebuild the list behind the plain one with each tip line between its two edges
        // (the extent below pairs consecutive lines), then drop the plain one.
        for k in 0..n {
            let (prev, next) = (edges[(k + n - 1) % n], edges[k]);
            if let Some(tip) = tip_line(prev, next) {
                edges.push(tip);
            }
            edges.push(next);
        }
        edges.drain(..n);
    }
    // The band {d > -0.5} is the polygon with every edge line pushed out by half a pixel;
    // its corners are where consecutive pushed lines meet.
    let inf = f64::INFINITY;
    let mut extent = Extent {
        u0: inf,
        u1: -inf,
        v0: inf,
        v1: -inf,
    };
    for (e, f) in edges.iter().zip(edges.iter().cycle().skip(1)) {
        let det = e.a * f.b - f.a * e.b;
        // Parallel neighbours (collinear vertices) add no corner.
        if det.abs() > 1e-9 {
            let (re, rf) = (-0.5 - e.c, -0.5 - f.c);
            let u = (re * f.b - rf * e.b) / det;
            let v = (e.a * rf - f.a * re) / det;
            extent = Extent {
                u0: min(extent.u0, u),
                u1: max(extent.u1, u),
                v0: min(extent.v0, v),
                v1: max(extent.v1, v),
            };
        }
    }
    let n_left = partition(edges, |e| e.inv_a > 0.0);
    let n_right = n_left + partition(&mut edges[n_left..], |e| e.inv_a < 0.0);
    let (left, rest) = edges.split_at(n_left);
    let (right, flat) = rest.split_at(n_right - n_left);
    Some(PixelPolygon {
        left,
        right,
        flat,
        extent,
    })
}

/// The supporting line across the tip of the corner from edge line `prev` to `next`, if the
/// corner is sharper than a right angle: normal along the corner's bisector, through the
/// vertex.
fn tip_line(prev: Edge, next: Edge) -> Option<Edge> {
    let det = prev.a * next.b - next.a * prev.b;
    if prev.a * next.a + prev.b * next.b >= 0.0 || det.abs() < 1e-9 {
        return None;
    }
    let u = (-prev.c * next.b + next.c * prev.b) / det;
    let v = (-prev.a * next.c + next.a * prev.c) / det;
    let (sa, sb) = (prev.a + next.a, prev.b + next.b);
    let len = (sa * sa + sb * sb).sqrt();
    let (a, b) = (sa / len, sb / len);
    Some(Edge {
        a,
        b,
        c: -(a * u + b * v),
        inv_a: if a.abs() > FLAT { 1.0 / a } else { 0.0 },
    })
}

/// Move the elements satisfying `keep` to the front (in no particular order); their count.
fn partition(edges: &mut [Edge], keep: impl Fn(&Edge) -> bool) -> usize {
    let mut k = 0;
    for i in 0..edges.len() {
        if keep(&edges[i]) {
            edges.swap(i, k);
            k += 1;
        }
    }
    k
}

/// What casts a shadow: a placed item of some height under a light.
struct Caster<'a> {
    place: &'a Placement,
    height: f64,
    light: &'a Light,
    camera: &'a Camera,
}

/// Rasterise the shadow of one shape into `sink`: the convex hull of its base and of its top
/// projected from the light onto the floor, less what the item itself hides.
///
/// The projected top is the base scaled about the light's foot by f = Lz / (Lz - h) > 1, so each
/// base edge has a parallel copy farther from the light. Outside the base the shadow is
/// exactly the union of the trapezoids swept by the edges that face away from the light (base
/// edge to its copy), which tile it; a polygon draws just those, so the hidden part under a
/// big item and the off-image shadows of walls on the border cost nothing. A disk (as a
/// circumscribed 32-gon) draws its whole hull instead, one polygon rather than sixteen slivers:
/// the hull keeps the base edge where it faces the light and the copy where it faces away,
/// joined along the light's rays at the silhouette vertices, in linear time.
fn cast_shadow(
    shape: &Shape,
    caster: &Caster,
    grid: Grid,
    points: &mut Vec<Vec2>,
    outline: &mut Vec<Vec2>,
    edges: &mut Vec<Edge>,
    sink: &mut ShadowSum,
) {
    const SIDES: usize = 32;
    let [lx, ly, lz] = caster.light.position;
    if lz.partial_cmp(&caster.height) != Some(Ordering::Greater) {
        return;
    }
    let map = &caster.place.map;
    points.clear();
    match shape {
        Shape::Polygon(vertices) => points.extend(vertices.iter().map(|&p| map.apply(p))),
        Shape::Circle { radius } => {
            if radius.partial_cmp(&0.0) != Some(Ordering::Greater) {
                return;
            }
            // Circumscribed, so the shadow contains the disk's own base.
            let r = radius / (std::f64::consts::PI / SIDES as f64).cos();
            let (s, c) = (std::f64::consts::TAU / SIDES as f64).sin_cos();
            let mut dir = [r, 0.0];
            for _ in 0..SIDES {
                points.push(map.apply(dir));
                dir = [c * dir[0] - s * dir[1], s * dir[0] + c * dir[1]];
            }
        }
    }
    let n = points.len();
    let area = signed_area(points);
    if n < 3 || area.is_nan() || area.abs() <= 1e-12 {
        return;
    }
    let projection = Projection {
        foot: caster.camera.world_to_pixel([lx, ly]),
        f: lz / (lz - caster.height),
        sign: area.signum(),
    };
    if let Shape::Polygon(_) = shape {
        for k in (0..n).filter(|&k| !projection.faces(points, k)) {
            let (p, q) = (points[k], points[(k + 1) % n]);
            outline.clear();
            outline.extend([p, q, projection.top(q), projection.top(p)]);
            if let Some(polygon) = polygon_edges(outline, edges, true) {
                raster(&polygon, grid, sink);
            }
        }
    } else {
        projection.hull(points, outline);
        if let Some(polygon) = polygon_edges(outline, edges, true) {
            raster(&polygon, grid, sink);
        }
    }
}

/// The central projection of a shape's top onto the floor, pixel space.
struct Projection {
    /// The light's foot.
    foot: Vec2,
    /// Lz / (Lz - h) > 1.
    f: f64,
    /// Orientation of the base outline (sign of its signed area).
    sign: f64,
}

impl Projection {
    /// Where the top's copy of base vertex `p` lands.
    fn top(&self, p: Vec2) -> Vec2 {
        let l = self.foot;
        [l[0] + (p[0] - l[0]) * self.f, l[1] + (p[1] - l[1]) * self.f]
    }

    /// Whether edge k of `base` (vertex k to k + 1) faces the light: the foot is outside its
    /// line.
    fn faces(&self, base: &[Vec2], k: usize) -> bool {
        let (p, q, l) = (base[k], base[(k + 1) % base.len()], self.foot);
        self.sign * ((q[0] - p[0]) * (l[1] - p[1]) - (q[1] - p[1]) * (l[0] - p[0])) < 0.0
    }

    /// The convex hull of a convex `base` and its projected copy, into `hull`: base edges
    /// that face the light, copies of those that face away, joined along the light's rays.
    fn hull(&self, base: &[Vec2], hull: &mut Vec<Vec2>) {
        hull.clear();
        let mut before = self.faces(base, base.len() - 1);
        for (k, &p) in base.iter().enumerate() {
            let after = self.faces(base, k);
            match (before, after) {
                (true, true) => hull.push(p),
                (false, false) => hull.push(self.top(p)),
                (true, false) => hull.extend([p, self.top(p)]),
                (false, true) => hull.extend([self.top(p), p]),
            }
            before = after;
        }
    }
}

#[cfg(test)]
mod tests {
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

    fn check_warp(
        a: &Frame,
        b: &Frame,
        cam: &Camera,
        block: &Pose,
        flow: &[f32],
        res: usize,
    ) -> Warp {
        let (mut checked, mut on_block, mut err) = (0, 0, 0.0);
        let margin = 1.5 / cam.scale();
        for i in 0..res {
            for j in 0..res {
                let k = i * res + j;
                let q = centre(i, j);
                if a.ids[k] != BLOCK || t_depth(block.inverse_apply(cam.pixel_to_world(q))) < margin
                {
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
            if (id == BLOCK && px(&dark, k) == [230, 230, 240])
                || (id == 3 && px(&dark, k) == [250; 3])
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
        let turn = |o: Vec2, a: Vec2, b: Vec2| {
            (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
        };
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
}
