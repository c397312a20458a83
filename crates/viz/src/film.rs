//! The filmstrip: a grid of time steps, each a column of RGB, overlay and flow pictures.

use std::collections::BTreeSet;

use manirep_data::Image;

use crate::canvas::Canvas;
use crate::color::{flow_color, id_color};
use crate::font::{LINE_HEIGHT, text_width};

/// Background of the strip: dark grey, so that white (still) flow pixels stand out.
pub(crate) const BACKGROUND: [u8; 3] = [34, 36, 40];
/// Colour of text.
pub(crate) const INK: [u8; 3] = [236, 236, 236];
/// Tint of a binary mask in the overlay row.
pub(crate) const MASK_COLOR: [u8; 3] = [255, 60, 255];
/// Space around the whole picture and between bands, title and legend.
pub(crate) const MARGIN: usize = 8;
/// Space between columns and between the pictures of one column.
pub(crate) const GAP: usize = 4;
/// Size of every piece of text, in lines of [`LINE_HEIGHT`] pixels.
pub(crate) const TEXT_SCALE: usize = 2;
/// Height of one line of text.
pub(crate) const LINE: usize = LINE_HEIGHT * TEXT_SCALE;
/// Radius of the flow colour wheel in the legend.
const WHEEL_RADIUS: usize = 40;

/// One time step of a filmstrip.
#[derive(Clone, Debug)]
pub struct FilmFrame<'a> {
    /// The camera image.
    pub rgb: &'a Image,
    /// Instance id of every pixel (`height * width`, row-major); 0 is background.
    pub ids: Option<&'a [u8]>,
    /// Binary mask (`height * width`, nonzero = set); drawn only when `ids` is `None`.
    pub mask: Option<&'a [u8]>,
    /// Optical flow, `height * width * 2` values `(du, dv)` in pixels, v pointing down.
    pub flow: Option<&'a [f32]>,
    /// Text under the column, e.g. "t=12".
    pub label: String,
}

impl<'a> FilmFrame<'a> {
    /// A frame with only its RGB image and label.
    pub fn new(rgb: &'a Image, label: impl Into<String>) -> Self {
        Self {
            rgb,
            ids: None,
            mask: None,
            flow: None,
            label: label.into(),
        }
    }
}

/// How a filmstrip is laid out.
#[derive(Clone, Debug)]
pub struct FilmOptions {
    /// Integer upscaling of every picture (nearest neighbour); 0 counts as 1. Default 2.
    pub scale: usize,
    /// Frames per band of rows before wrapping; 0 counts as 1. Default 10.
    pub max_columns: usize,
    /// Flow magnitude in pixels drawn fully saturated; `None` takes the largest finite
    /// magnitude over all frames (1 px when there is no motion at all).
    pub flow_max: Option<f32>,
    /// Text on the top line.
    pub title: String,
    /// Names shown in the id legend, e.g. `(3, "block")`; ids without a name show the number.
    pub id_names: Vec<(u8, String)>,
}

impl Default for FilmOptions {
    fn default() -> Self {
        Self {
            scale: 2,
            max_columns: 10,
            flow_max: None,
            title: String::new(),
            id_names: Vec::new(),
        }
    }
}

/// What the legend panel at the right holds.
struct Legend {
    /// Flow saturation scale, when a flow row is shown.
    flow_max: Option<f32>,
    /// Lines of the id legend: swatch colour and text.
    entries: Vec<([u8; 3], String)>,
}

impl Legend {
    fn is_empty(&self) -> bool {
        self.flow_max.is_none() && self.entries.is_empty()
    }

    fn wheel_block(&self) -> (usize, usize) {
        let tag = text_width("+u", TEXT_SCALE);
        let d = 2 * WHEEL_RADIUS + 1;
        (2 * (tag + GAP) + d, 2 * (LINE + GAP) + d)
    }

    fn flow_lines(max: f32) -> [String; 2] {
        [
            format!("|flow| = {} px", format_px(max)),
            "at the rim".to_string(),
        ]
    }

    /// Width and height of the drawn legend.
    fn size(&self) -> (usize, usize) {
        let mut w = 0;
        let mut h = 0;
        if let Some(max) = self.flow_max {
            let (bw, bh) = self.wheel_block();
            w = w.max(bw).max(text_width("flow", TEXT_SCALE));
            h += LINE + GAP + bh + GAP;
            for line in Self::flow_lines(max) {
                w = w.max(text_width(&line, TEXT_SCALE));
                h += LINE + GAP;
            }
        }
        if !self.entries.is_empty() {
            if h > 0 {
                h += MARGIN;
            }
            w = w.max(text_width("ids", TEXT_SCALE));
            h += LINE + GAP;
            for (_, text) in &self.entries {
                w = w.max(LINE + GAP + text_width(text, TEXT_SCALE));
                h += LINE + GAP;
            }
        }
        (w, h)
    }

    fn draw(&self, canvas: &mut Canvas, x: usize, mut y: usize) {
        if let Some(max) = self.flow_max {
            canvas.text(x, y, "flow", INK, TEXT_SCALE);
            y += LINE + GAP;
            let (bw, bh) = self.wheel_block();
            let tag = text_width("+u", TEXT_SCALE);
            let cx = x + bw / 2;
            let cy = y + bh / 2;
            draw_wheel(canvas, cx, cy);
            canvas.text(cx - tag / 2, y, "-v", INK, TEXT_SCALE);
            canvas.text(cx - tag / 2, y + bh - LINE, "+v", INK, TEXT_SCALE);
            canvas.text(x, cy - LINE / 2, "-u", INK, TEXT_SCALE);
            canvas.text(x + bw - tag, cy - LINE / 2, "+u", INK, TEXT_SCALE);
            y += bh + GAP;
            for line in Self::flow_lines(max) {
                canvas.text(x, y, &line, INK, TEXT_SCALE);
                y += LINE + GAP;
            }
            y += MARGIN;
        }
        if !self.entries.is_empty() {
            canvas.text(x, y, "ids", INK, TEXT_SCALE);
            y += LINE + GAP;
            for (color, text) in &self.entries {
                canvas.fill_rect(x, y, LINE, LINE, *color);
                canvas.text(x + LINE + GAP, y, text, INK, TEXT_SCALE);
                y += LINE + GAP;
            }
        }
    }
}

/// The flow colour wheel centred at (`cx`, `cy`): each pixel shows the colour of a flow equal
/// to its offset from the centre, saturating at the rim.
fn draw_wheel(canvas: &mut Canvas, cx: usize, cy: usize) {
    let r = WHEEL_RADIUS as isize;
    let rim = WHEEL_RADIUS as f32;
    for dy in -r..=r {
        for dx in -r..=r {
            let (u, v) = (dx as f32, dy as f32);
            if u.hypot(v) <= rim + 0.5 {
                canvas.set_pixel(cx as isize + dx, cy as isize + dy, flow_color(u, v, rim));
            }
        }
    }
}

/// A flow scale as short text: "0.75", "3.5", "12", "120".
fn format_px(x: f32) -> String {
    let s = if x >= 100.0 {
        format!("{x:.0}")
    } else if x >= 10.0 {
        format!("{x:.1}")
    } else {
        format!("{x:.2}")
    };
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// Where everything of a filmstrip goes.
struct Layout {
    /// Upscaling of the pictures.
    scale: usize,
    /// Columns per band.
    per_band: usize,
    /// Upscaled height of the tallest frame: the height of each picture row.
    pic_h: usize,
    /// Width of a column: the widest upscaled frame or label.
    cell_w: usize,
    /// Height of a band: its picture rows and the label line.
    band_h: usize,
    /// Top of the first band.
    grid_y: usize,
    /// Size of all bands together.
    grid_w: usize,
    grid_h: usize,
}

impl Layout {
    fn new(frames: &[FilmFrame], opts: &FilmOptions, rows: usize) -> Self {
        let scale = opts.scale.max(1);
        let per_band = opts.max_columns.max(1);
        let columns = per_band.min(frames.len());
        let bands = frames.len().div_ceil(per_band);
        let pic_w = frames.iter().map(|f| f.rgb.width).max().unwrap_or(0) * scale;
        let pic_h = frames.iter().map(|f| f.rgb.height).max().unwrap_or(0) * scale;
        let label_w = frames
            .iter()
            .map(|f| text_width(&f.label, TEXT_SCALE))
            .max()
            .unwrap_or(0);
        let cell_w = pic_w.max(label_w);
        let band_h = rows * (pic_h + GAP) + LINE;
        Self {
            scale,
            per_band,
            pic_h,
            cell_w,
            band_h,
            grid_y: MARGIN + LINE + MARGIN,
            grid_w: (columns * (cell_w + GAP)).saturating_sub(GAP),
            grid_h: (bands * (band_h + MARGIN)).saturating_sub(MARGIN),
        }
    }

    /// Top-left corner of frame `i`'s column.
    fn cell(&self, i: usize) -> (usize, usize) {
        let (band, col) = (i / self.per_band, i % self.per_band);
        (
            MARGIN + col * (self.cell_w + GAP),
            self.grid_y + band * (self.band_h + MARGIN),
        )
    }
}

fn check_len(what: &str, label: &str, got: usize, want: usize) {
    assert_eq!(
        got, want,
        "frame {label:?}: {what} has {got} values, its image needs {want}"
    );
}

/// Draws `frames` as a filmstrip.
///
/// Layout: the title on the top line; then one column per frame, wrapping after
/// `opts.max_columns` columns into a new band. A column stacks the RGB frame, then (when any
/// frame has ids or a mask) the frame tinted 50 % with its instance colours or mask, then
/// (when any frame has flow) the flow picture, and the frame's label underneath. A frame
/// lacking an overlay or flow that others have leaves that place empty. At the right, a legend
/// shows the flow colour wheel with its directions and saturation scale, and the ids present
/// with their colours and names.
///
/// # Panics
/// When a frame's `ids`, `mask` or `flow` length does not match its image size.
pub fn filmstrip(frames: &[FilmFrame], opts: &FilmOptions) -> Canvas {
    for f in frames {
        let n = f.rgb.height * f.rgb.width;
        check_len("rgb", &f.label, f.rgb.data.len(), n * 3);
        if let Some(ids) = f.ids {
            check_len("ids", &f.label, ids.len(), n);
        }
        if let Some(mask) = f.mask {
            check_len("mask", &f.label, mask.len(), n);
        }
        if let Some(flow) = f.flow {
            check_len("flow", &f.label, flow.len(), n * 2);
        }
    }
    let show_overlay = frames.iter().any(|f| f.ids.is_some() || f.mask.is_some());
    let show_flow = frames.iter().any(|f| f.flow.is_some());
    let rows = 1 + usize::from(show_overlay) + usize::from(show_flow);
    let layout = Layout::new(frames, opts, rows);

    let flow_max = show_flow.then(|| {
        opts.flow_max.unwrap_or_else(|| {
            let largest = frames
                .iter()
                .filter_map(|f| f.flow)
                .flat_map(|flow| flow.chunks_exact(2))
                .map(|d| d[0].hypot(d[1]))
                .filter(|m| m.is_finite())
                .fold(0.0f32, f32::max);
            if largest > 0.0 { largest } else { 1.0 }
        })
    });
    let legend = Legend {
        flow_max,
        entries: id_entries(frames, opts),
    };

    let (legend_w, legend_h) = legend.size();
    let mut width = MARGIN + layout.grid_w + MARGIN;
    if !legend.is_empty() {
        width += MARGIN + legend_w + MARGIN;
    }
    width = width.max(MARGIN + text_width(&opts.title, TEXT_SCALE) + MARGIN);
    let height = layout.grid_y + layout.grid_h.max(legend_h) + MARGIN;

    let mut canvas = Canvas::new(width, height, BACKGROUND);
    canvas.text(MARGIN, MARGIN, &opts.title, INK, TEXT_SCALE);
    for (i, f) in frames.iter().enumerate() {
        let (x, mut y) = layout.cell(i);
        canvas.blit(f.rgb, x, y, layout.scale);
        y += layout.pic_h + GAP;
        if show_overlay {
            if let Some(tinted) = overlay(f) {
                canvas.blit(&tinted, x, y, layout.scale);
            }
            y += layout.pic_h + GAP;
        }
        if let (Some(flow), Some(max)) = (f.flow, flow_max) {
            canvas.blit(&flow_image(f.rgb, flow, max), x, y, layout.scale);
        }
        if show_flow {
            y += layout.pic_h + GAP;
        }
        canvas.text(x, y, &f.label, INK, TEXT_SCALE);
    }
    if !legend.is_empty() {
        legend.draw(
            &mut canvas,
            MARGIN + layout.grid_w + 2 * MARGIN,
            layout.grid_y,
        );
    }
    canvas
}

/// Legend lines for the ids present in any frame (and "mask" when a mask is drawn).
fn id_entries(frames: &[FilmFrame], opts: &FilmOptions) -> Vec<([u8; 3], String)> {
    let mut present = BTreeSet::new();
    let mut any_mask = false;
    for f in frames {
        match (f.ids, f.mask) {
            (Some(ids), _) => present.extend(ids.iter().copied().filter(|&id| id != 0)),
            (None, Some(_)) => any_mask = true,
            (None, None) => {}
        }
    }
    let mut entries: Vec<_> = present
        .into_iter()
        .map(|id| {
            let text = match opts.id_names.iter().find(|(n, _)| *n == id) {
                Some((_, name)) => format!("{id} {name}"),
                None => id.to_string(),
            };
            (id_color(id), text)
        })
        .collect();
    if any_mask {
        entries.push((MASK_COLOR, "mask".to_string()));
    }
    entries
}

/// The frame with its ids (or else its mask) blended in at 50 %; `None` if it has neither.
fn overlay(f: &FilmFrame) -> Option<Image> {
    let tint: Vec<Option<[u8; 3]>> = match (f.ids, f.mask) {
        (Some(ids), _) => ids
            .iter()
            .map(|&id| (id != 0).then(|| id_color(id)))
            .collect(),
        (None, Some(mask)) => mask
            .iter()
            .map(|&m| (m != 0).then_some(MASK_COLOR))
            .collect(),
        (None, None) => return None,
    };
    let mut out = f.rgb.clone();
    for (px, t) in out.data.chunks_exact_mut(3).zip(tint) {
        if let Some(c) = t {
            for (p, c) in px.iter_mut().zip(c) {
                *p = (u16::from(*p) + u16::from(c)).div_ceil(2) as u8;
            }
        }
    }
    Some(out)
}

/// The flow of a frame as an image of flow colours.
fn flow_image(rgb: &Image, flow: &[f32], max: f32) -> Image {
    let mut out = Image::new(rgb.height, rgb.width);
    for (px, d) in out.data.chunks_exact_mut(3).zip(flow.chunks_exact(2)) {
        px.copy_from_slice(&flow_color(d[0], d[1], max));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `h` x `w` image whose every pixel differs from its neighbours.
    fn pattern(h: usize, w: usize, seed: u8) -> Image {
        let mut img = Image::new(h, w);
        for (i, b) in img.data.iter_mut().enumerate() {
            *b = (i as u8).wrapping_mul(37).wrapping_add(seed);
        }
        img
    }

    fn opts(scale: usize, max_columns: usize) -> FilmOptions {
        FilmOptions {
            scale,
            max_columns,
            title: "t".into(),
            ..FilmOptions::default()
        }
    }

    #[test]
    fn dimensions_follow_frames_scale_columns_and_rows() {
        let (h, w) = (6, 10);
        let imgs: Vec<_> = (0..5).map(|i| pattern(h, w, i)).collect();
        let frames: Vec<_> = imgs.iter().map(|im| FilmFrame::new(im, "")).collect();
        // 5 frames, 2 per band -> 3 bands of 2 columns; RGB row only, no legend.
        let c = filmstrip(&frames, &opts(3, 2));
        let cell_w = w * 3;
        let band_h = h * 3 + GAP + LINE;
        assert_eq!(c.width, MARGIN + 2 * cell_w + GAP + MARGIN);
        assert_eq!(
            c.height,
            MARGIN + LINE + MARGIN + 3 * band_h + 2 * MARGIN + MARGIN
        );
        assert_eq!(c.data.len(), c.width * c.height * 3);

        // All frames in one band.
        let one = filmstrip(&frames, &opts(3, 10));
        assert_eq!(one.width, MARGIN + 5 * cell_w + 4 * GAP + MARGIN);
        assert_eq!(one.height, MARGIN + LINE + MARGIN + band_h + MARGIN);

        // A mask on one frame adds an overlay row to every band.
        let mask = vec![1u8; h * w];
        let mut masked = frames.clone();
        masked[4].mask = Some(&mask);
        let m = filmstrip(&masked, &opts(3, 2));
        assert_eq!(m.height, c.height + 3 * (h * 3 + GAP));
        assert!(m.width > c.width, "the mask legend takes room at the right");

        // Flow adds a row too; the wheel legend sets a minimum height.
        let flow = vec![0.5f32; h * w * 2];
        let mut flowing = masked.clone();
        flowing[0].flow = Some(&flow);
        let f = filmstrip(&flowing, &opts(3, 2));
        assert_eq!(f.height, m.height + 3 * (h * 3 + GAP));
    }

    #[test]
    fn long_labels_widen_columns_and_long_titles_widen_the_canvas() {
        let img = pattern(2, 2, 0);
        let frames = [FilmFrame::new(&img, "a long label")];
        let c = filmstrip(&frames, &opts(1, 10));
        assert_eq!(
            c.width,
            MARGIN + text_width("a long label", TEXT_SCALE) + MARGIN
        );
        let mut o = opts(1, 10);
        o.title = "a much longer title than the label".into();
        let t = filmstrip(&frames, &o);
        assert_eq!(t.width, MARGIN + text_width(&o.title, TEXT_SCALE) + MARGIN);
    }

    #[test]
    fn rgb_of_frame_zero_appears_upscaled_in_place() {
        let (h, w, s) = (5, 7, 3);
        let a = pattern(h, w, 0);
        let b = pattern(h, w, 100);
        let ids = vec![2u8; h * w];
        let flow = vec![1.0f32; h * w * 2];
        let frames = [
            FilmFrame {
                rgb: &a,
                ids: Some(&ids),
                mask: None,
                flow: Some(&flow),
                label: "t=0".into(),
            },
            FilmFrame::new(&b, "t=1"),
        ];
        let c = filmstrip(&frames, &opts(s, 10));
        let (x0, y0) = (MARGIN, MARGIN + LINE + MARGIN);
        for y in 0..h * s {
            for x in 0..w * s {
                let i = ((y / s) * w + x / s) * 3;
                let want = [a.data[i], a.data[i + 1], a.data[i + 2]];
                assert_eq!(c.pixel(x0 + x, y0 + y), Some(want), "at ({x}, {y})");
            }
        }
        // Frame 1 starts one column further right; here the label is wider than the picture.
        let cell_w = text_width("t=0", TEXT_SCALE);
        assert!(cell_w > w * s);
        let x1 = x0 + cell_w + GAP;
        assert_eq!(c.pixel(x1, y0), Some([b.data[0], b.data[1], b.data[2]]));
        // The overlay below frame 0 is the 50 % blend with id 2's colour.
        let oy = y0 + h * s + GAP;
        let tint = id_color(2);
        let blend: Vec<u8> = (0..3)
            .map(|k| ((f32::from(a.data[k]) + f32::from(tint[k])) / 2.0).round() as u8)
            .collect();
        assert_eq!(c.pixel(x0, oy).unwrap().to_vec(), blend);
        // Frame 1 has no ids: its overlay place stays background.
        assert_eq!(c.pixel(x1, oy), Some(BACKGROUND));
        // The flow row is saturated (the only magnitude is the maximum).
        let fy = oy + h * s + GAP;
        assert_eq!(c.pixel(x0, fy), Some(flow_color(1.0, 1.0, 2f32.sqrt())));
    }

    #[test]
    fn flow_scale_defaults_to_the_largest_magnitude() {
        let img = pattern(1, 2, 0);
        let flow = [3.0f32, 4.0, 0.0, 0.0];
        let frames = [FilmFrame {
            flow: Some(&flow),
            ..FilmFrame::new(&img, "")
        }];
        let c = filmstrip(&frames, &opts(1, 10));
        let fy = MARGIN + LINE + MARGIN + 1 + GAP;
        assert_eq!(c.pixel(MARGIN, fy), Some(flow_color(3.0, 4.0, 5.0)));
        assert_eq!(c.pixel(MARGIN + 1, fy), Some([255, 255, 255]));
        let mut o = opts(1, 10);
        o.flow_max = Some(10.0);
        let c = filmstrip(&frames, &o);
        assert_eq!(c.pixel(MARGIN, fy), Some(flow_color(3.0, 4.0, 10.0)));
    }

    #[test]
    fn legend_lists_present_ids_with_names() {
        let img = pattern(2, 2, 0);
        let ids = [0u8, 3, 3, 7];
        let frames = [FilmFrame {
            ids: Some(&ids),
            ..FilmFrame::new(&img, "")
        }];
        let o = FilmOptions {
            id_names: vec![(3, "block".into()), (4, "agent".into())],
            ..FilmOptions::default()
        };
        let e = id_entries(&frames, &o);
        assert_eq!(
            e,
            vec![(id_color(3), "3 block".into()), (id_color(7), "7".into())]
        );
        let mask = [0u8, 1, 0, 0];
        let masked = [FilmFrame {
            mask: Some(&mask),
            ..FilmFrame::new(&img, "")
        }];
        assert_eq!(id_entries(&masked, &o), vec![(MASK_COLOR, "mask".into())]);
        let c = filmstrip(&masked, &FilmOptions::default());
        let (x, y) = (MARGIN, MARGIN + LINE + MARGIN + 2 * 2 + GAP);
        let p = |i: usize| [img.data[i], img.data[i + 1], img.data[i + 2]];
        assert_eq!(c.pixel(x, y), Some(p(0)), "unmasked pixel untouched");
        assert_ne!(c.pixel(x + 2, y), Some(p(3)), "masked pixel tinted");
    }

    #[test]
    fn no_frames_gives_a_title_only_canvas() {
        let c = filmstrip(&[], &opts(2, 10));
        assert_eq!(c.height, MARGIN + LINE + MARGIN + MARGIN);
        assert_eq!(c.width, MARGIN + text_width("t", TEXT_SCALE) + MARGIN);
    }

    #[test]
    fn short_flow_scale_text() {
        assert_eq!(format_px(3.0), "3");
        assert_eq!(format_px(0.75), "0.75");
        assert_eq!(format_px(12.34), "12.3");
        assert_eq!(format_px(123.4), "123");
    }

    #[test]
    #[should_panic(expected = "flow has 3 values")]
    fn wrong_flow_length_panics_with_the_label() {
        let img = pattern(1, 2, 0);
        let flow = [0.0f32; 3];
        let frames = [FilmFrame {
            flow: Some(&flow),
            ..FilmFrame::new(&img, "t=3")
        }];
        filmstrip(&frames, &FilmOptions::default());
    }
}
