//! The coverage rasteriser: shapes as edge lines in pixel space, the rows and spans their
//! anti-aliasing band reaches, and the sinks that paint, sum coverage or cast shadows.

use super::*;

/// A 2-D affine map [a b c; d e f] acting on column vectors (x, y, 1).
#[derive(Clone, Copy, Debug)]
pub(super) struct Affine(pub(super) [f64; 6]);

impl Affine {
    pub(super) fn pose(p: &Pose) -> Self {
        let (s, c) = p.angle.sin_cos();
        Self([c, -s, p.x, s, c, p.y])
    }

    pub(super) fn apply(&self, p: Vec2) -> Vec2 {
        let [a, b, c, d, e, f] = self.0;
        [a * p[0] + b * p[1] + c, d * p[0] + e * p[1] + f]
    }

    /// `self` applied after `inner`.
    pub(super) fn then_after(&self, inner: &Affine) -> Affine {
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

    pub(super) fn inverse(&self) -> Affine {
        let [a, b, c, d, e, f] = self.0;
        let det = a * e - b * d;
        let (ia, ib, id, ie) = (e / det, -b / det, -d / det, a / det);
        Affine([ia, ib, -(ia * c + ib * f), id, ie, -(id * c + ie * f)])
    }
}

/// Whether an item stands above the floor (casts shadows, is drawn after the flat items).
pub(super) fn raised(item: &Item) -> bool {
    item.height > 0.0
}

/// Image size, passed around together.
#[derive(Clone, Copy)]
pub(super) struct Grid {
    pub(super) w: usize,
    pub(super) h: usize,
}

/// A line a * u + b * v + c = 0 in pixel space with (a, b) the unit normal pointing into the
/// polygon, so that the expression is the signed distance in pixels (positive inside).
#[derive(Clone, Copy, Debug)]
pub(super) struct Edge {
    pub(super) a: f64,
    pub(super) b: f64,
    pub(super) c: f64,
    /// 1 / a, or 0 for an edge parallel to the rows (whose a is treated as 0).
    pub(super) inv_a: f64,
}

/// The smaller of two values (a plain comparison: one instruction, unlike the NaN-aware
/// `f64::min`; NaN shapes are rejected per row anyway).
pub(super) fn min(a: f64, b: f64) -> f64 {
    if a < b { a } else { b }
}

/// The larger of two values, see [`min`].
pub(super) fn max(a: f64, b: f64) -> f64 {
    if a > b { a } else { b }
}

/// |a| below which an edge counts as parallel to the rows.
pub(super) const FLAT: f64 = 1e-12;

/// Bounding box [u0, u1] x [v0, v1] (pixel space) of where a shape's coverage is positive:
/// the shape grown by its half-pixel anti-aliasing band.
#[derive(Clone, Copy, Debug)]
pub(super) struct Extent {
    pub(super) u0: f64,
    pub(super) u1: f64,
    pub(super) v0: f64,
    pub(super) v1: f64,
}

/// Where a shape covers pixels: its extent, per-row spans and the signed distance.
pub(super) trait Cover {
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
pub(super) struct RowMemo {
    pub(super) valid: bool,
    pub(super) overflow: bool,
    pub(super) len: usize,
    pub(super) pixels: [(usize, f32, bool); 8],
    pub(super) span: (usize, usize),
}

impl RowMemo {
    pub(super) fn new() -> Self {
        Self {
            valid: false,
            overflow: false,
            len: 0,
            pixels: [(0, 0.0, false); 8],
            span: (0, 0),
        }
    }

    pub(super) fn record(&mut self, j: usize, coverage: f32, inside: bool) {
        if self.len < self.pixels.len() {
            self.pixels[self.len] = (j, coverage, inside);
            self.len += 1;
        } else {
            self.overflow = true;
        }
    }

    pub(super) fn replay<S: Sink>(&self, i: usize, sink: &mut S) {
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
pub(super) struct RowSpans {
    /// Open u-interval where every varying line exceeds -0.5 (coverage may be positive).
    pub(super) lo: f64,
    pub(super) hi: f64,
    /// Open u-interval where every varying line exceeds 0.5.
    pub(super) plateau_lo: f64,
    pub(super) plateau_hi: f64,
    /// Minimum of the row-parallel lines at this row (infinite when there are none).
    pub(super) flat: f64,
}

/// A convex polygon's edge lines, split by which side of a row they bound: `left` lines have
/// a > 0 (they bound u from below), `right` lines a < 0, `flat` lines are parallel to the rows.
pub(super) struct PixelPolygon<'a> {
    pub(super) left: &'a [Edge],
    pub(super) right: &'a [Edge],
    pub(super) flat: &'a [Edge],
    pub(super) extent: Extent,
}

/// Minimum of the edge lines at (u, v), starting from `init`.
#[inline]
pub(super) fn min_lines(edges: &[Edge], u: f64, v: f64, init: f64) -> f64 {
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

pub(super) struct PixelCircle {
    pub(super) cu: f64,
    pub(super) cv: f64,
    pub(super) r: f64,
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
pub(super) trait Sink {
    fn span(&mut self, i: usize, j0: usize, j1: usize, coverage: f32, inside: bool);
    fn pixel(&mut self, i: usize, j: usize, coverage: f32, inside: bool);
}

// Pixel indices go through i64 on their way to and from f64: on baseline x86-64 (SSE2 only)
// that is one instruction each way, where usize takes a multi-instruction unsigned sequence,
// and `floor` / `ceil` are library calls.

/// A pixel index as f64.
#[inline]
pub(super) fn fidx(i: usize) -> f64 {
    i as i64 as f64
}

/// floor(x) clamped to 0..=n (by truncation of the clamped value).
#[inline]
pub(super) fn floor_index(x: f64, n: usize) -> usize {
    x.clamp(0.0, fidx(n)) as i64 as usize
}

/// ceil(x) clamped to 0..=n.
#[inline]
pub(super) fn ceil_index(x: f64, n: usize) -> usize {
    let c = x.clamp(0.0, fidx(n));
    let t = c as i64;
    (t + i64::from((t as f64) < c)) as usize
}

/// Visit every pixel of `shape` with non-zero coverage, clipped to the image.
pub(super) fn raster<C: Cover, S: Sink>(shape: &C, grid: Grid, sink: &mut S) {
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
pub(super) fn coverage(d: f64) -> f32 {
    let c = (0.5 + d) as f32;
    if c < 1.0 { c } else { 1.0 }
}

/// Coverage as an 8-bit blend weight in 0..=256.
pub(super) fn weight(coverage: f32) -> u32 {
    (coverage * 256.0 + 0.5) as u32
}

/// Blend `color` over the pixel with weight `a` in 0..=256 (256 replaces it).
pub(super) fn blend(px: &mut [u8], color: [u8; 3], a: u32) {
    for (p, &c) in px.iter_mut().zip(&color) {
        *p = ((*p as u32 * (256 - a) + c as u32 * a + 128) >> 8) as u8;
    }
}

/// Paints a single-shape item straight into the image.
pub(super) struct Paint<'a> {
    pub(super) rgb: &'a mut [u8],
    pub(super) ids: &'a mut [u8],
    pub(super) w: usize,
    pub(super) color: [u8; 3],
    pub(super) id: u8,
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
pub(super) struct CoverageSum<'a> {
    pub(super) mask: &'a mut Mask,
    pub(super) ids: &'a mut [u8],
    pub(super) w: usize,
    pub(super) id: u8,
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
pub(super) struct ShadowSum<'a> {
    pub(super) mask: &'a mut Mask,
    pub(super) w: usize,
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
pub(super) struct Mask {
    pub(super) values: Vec<f32>,
    /// Touched index ranges [a, b); may overlap.
    pub(super) spans: Vec<(usize, usize)>,
}

impl Mask {
    pub(super) fn reset(&mut self, n: usize) {
        self.values.clear();
        self.values.resize(n, 0.0);
        self.spans.clear();
    }

    pub(super) fn touch(&mut self, a: usize, b: usize) {
        match self.spans.last_mut() {
            Some(last) if last.1 == a => last.1 = b,
            _ => self.spans.push((a, b)),
        }
    }

    /// Hand every non-zero value to `f` (with its pixel index) and zero it again.
    pub(super) fn drain(&mut self, mut f: impl FnMut(usize, f32)) {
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
