//! The one typeface of every picture: DejaVu Sans (`fonts/DejaVuSans.ttf`, its licence beside
//! it), embedded in the binary so that charts and filmstrips look the same on every machine.
//! Charts draw it through plotters ([`register`]); canvases rasterise it anti-aliased
//! ([`draw`]).
//!
//! Text sizes are in lines: a size-`s` line of text is [`LINE_HEIGHT`]` * s` pixels tall,
//! ascenders and descenders included.

use crate::canvas::Canvas;
use ab_glyph::{Font, FontRef, PxScale, ScaleFont};
use std::sync::OnceLock;

/// The embedded font file.
pub static DEJAVU_SANS: &[u8] = include_bytes!("../fonts/DejaVuSans.ttf");

/// The family name charts ask plotters for.
pub const FAMILY: &str = "sans-serif";

/// Pixels per unit of text size in one line of text.
pub const LINE_HEIGHT: usize = 8;

fn font() -> &'static FontRef<'static> {
    static FONT: OnceLock<FontRef<'static>> = OnceLock::new();
    FONT.get_or_init(|| FontRef::try_from_slice(DEJAVU_SANS).expect("the embedded font parses"))
}

/// Make [`FAMILY`] plotters' name for the embedded font (once per process).
pub fn register() {
    static DONE: OnceLock<()> = OnceLock::new();
    DONE.get_or_init(|| {
        plotters::style::register_font(FAMILY, plotters::style::FontStyle::Normal, DEJAVU_SANS)
            .unwrap_or_else(|_| panic!("the embedded font parses"));
    });
}

/// The font scaled so that a line (ascent to descent) is `size` lines tall.
fn scaled(size: usize) -> ab_glyph::PxScaleFont<&'static FontRef<'static>> {
    let f = font();
    let unit = f.as_scaled(PxScale::from(1.0));
    let em_per_line = unit.ascent() - unit.descent();
    let px = (LINE_HEIGHT * size.max(1)) as f32 / em_per_line;
    f.as_scaled(PxScale::from(px))
}

/// Width in pixels of `s` (its widest line) at text size `size`.
pub fn text_width(s: &str, size: usize) -> usize {
    let f = scaled(size);
    s.split('\n')
        .map(|line| {
            let mut w = 0.0f32;
            let mut prev = None;
            for c in line.chars() {
                let id = f.glyph_id(c);
                if let Some(p) = prev {
                    w += f.kern(p, id);
                }
                w += f.h_advance(id);
                prev = Some(id);
            }
            w.ceil() as usize
        })
        .max()
        .unwrap_or(0)
}

/// Draw `s` with its top-left corner at (`x`, `y`) at text size `size`, blending `color` over
/// the canvas by each pixel's glyph coverage; `'\n'` starts a new line. Returns the x just
/// past the end of the last line.
pub fn draw(
    canvas: &mut Canvas,
    x: usize,
    y: usize,
    s: &str,
    color: [u8; 3],
    size: usize,
) -> usize {
    let f = scaled(size);
    let line = (LINE_HEIGHT * size.max(1)) as f32;
    let mut end = x;
    for (row, text) in s.split('\n').enumerate() {
        let baseline = y as f32 + row as f32 * line + f.ascent();
        let mut pen = x as f32;
        let mut prev = None;
        for c in text.chars() {
            let id = f.glyph_id(c);
            if let Some(p) = prev {
                pen += f.kern(p, id);
            }
            let glyph = id.with_scale_and_position(f.scale(), ab_glyph::point(pen, baseline));
            if let Some(outline) = font().outline_glyph(glyph) {
                let b = outline.px_bounds();
                outline.draw(|gx, gy, coverage| {
                    let px = b.min.x as isize + gx as isize;
                    let py = b.min.y as isize + gy as isize;
                    canvas.blend_pixel(px, py, color, coverage);
                });
            }
            pen += f.h_advance(id);
            prev = Some(id);
        }
        end = pen.ceil() as usize;
    }
    end
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn widths_grow_with_text_and_size() {
        assert_eq!(text_width("", 2), 0);
        let (a, ab) = (text_width("a", 2), text_width("ab", 2));
        assert!(a > 0 && ab > a, "{a} {ab}");
        assert!(text_width("ab", 4) >= 2 * ab - 2);
        assert_eq!(text_width("ab\na", 2), ab);
        // A proportional face: an "i" is narrower than an "m".
        assert!(text_width("i", 2) < text_width("m", 2));
    }

    #[test]
    fn drawn_text_is_anti_aliased_and_stays_in_its_line() {
        let mut c = Canvas::new(80, 40, [255, 255, 255]);
        let end = draw(&mut c, 2, 4, "Ag", [0, 0, 0], 2);
        assert_eq!(end, 2 + text_width("Ag", 2));
        let grays: std::collections::BTreeSet<u8> = c.data.chunks(3).map(|p| p[0]).collect();
        assert!(
            grays.contains(&0) || grays.iter().any(|&g| g < 40),
            "{grays:?}"
        );
        assert!(grays.len() > 10, "edges blend: {} levels", grays.len());
        // Ink only between the line's top and bottom (4 .. 4 + 16).
        for (i, p) in c.data.chunks(3).enumerate() {
            let y = i / 80;
            if p[0] < 250 {
                assert!((4..4 + 2 * LINE_HEIGHT).contains(&y), "ink at row {y}");
            }
        }
    }
}
