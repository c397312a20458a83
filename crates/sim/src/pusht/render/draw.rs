//! Drawing items: lighting and fill patterns, placing a shape in pixel space, polygon edges,
//! point-light shadows.

use super::*;

/// `color` times the scene intensity, clamped to the byte range.
pub(super) fn lit(color: [u8; 3], intensity: f32) -> [u8; 3] {
    color.map(|c| (c as f32 * intensity).clamp(0.0, 255.0).round() as u8)
}

/// Fill an RGB buffer with one colour by doubling copies (a handful of memcpys instead of a
/// loop over pixels).
pub(super) fn fill_pattern(rgb: &mut [u8], color: [u8; 3]) {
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
pub(super) fn draw_item(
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
pub(super) struct Placement {
    pub(super) map: Affine,
    pub(super) scale: f64,
}

impl Placement {
    pub(super) fn new(pose: &Pose, camera: &Camera) -> Self {
        Self {
            map: camera.affine().then_after(&Affine::pose(pose)),
            scale: camera.scale(),
        }
    }
}

/// Rasterise one shape of a placed item.
pub(super) fn raster_shape<S: Sink>(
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
pub(super) fn polygon_edges<'a>(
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
pub(super) fn tip_line(prev: Edge, next: Edge) -> Option<Edge> {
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
pub(super) fn partition(edges: &mut [Edge], keep: impl Fn(&Edge) -> bool) -> usize {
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
pub(super) struct Caster<'a> {
    pub(super) place: &'a Placement,
    pub(super) height: f64,
    pub(super) light: &'a Light,
    pub(super) camera: &'a Camera,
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
pub(super) fn cast_shadow(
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
pub(super) struct Projection {
    /// The light's foot.
    pub(super) foot: Vec2,
    /// Lz / (Lz - h) > 1.
    pub(super) f: f64,
    /// Orientation of the base outline (sign of its signed area).
    pub(super) sign: f64,
}

impl Projection {
    /// Where the top's copy of base vertex `p` lands.
    pub(super) fn top(&self, p: Vec2) -> Vec2 {
        let l = self.foot;
        [l[0] + (p[0] - l[0]) * self.f, l[1] + (p[1] - l[1]) * self.f]
    }

    /// Whether edge k of `base` (vertex k to k + 1) faces the light: the foot is outside its
    /// line.
    pub(super) fn faces(&self, base: &[Vec2], k: usize) -> bool {
        let (p, q, l) = (base[k], base[(k + 1) % base.len()], self.foot);
        self.sign * ((q[0] - p[0]) * (l[1] - p[1]) - (q[1] - p[1]) * (l[0] - p[0])) < 0.0
    }

    /// The convex hull of a convex `base` and its projected copy, into `hull`: base edges
    /// that face the light, copies of those that face away, joined along the light's rays.
    pub(super) fn hull(&self, base: &[Vec2], hull: &mut Vec<Vec2>) {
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
