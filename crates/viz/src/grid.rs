//! Labelled grids of equally sized pictures: one row per kind (input, truth, prediction), one
//! column per sample, as in the seed's ground-truth-versus-prediction figures.

use crate::canvas::Canvas;
use crate::font::{LINE_HEIGHT, text_width};
use manirep_data::Image;

const BACKGROUND: [u8; 3] = [32, 32, 36];
const TEXT: [u8; 3] = [235, 235, 235];
const GAP: usize = 4;
const TEXT_SCALE: usize = 2;

/// Rows of pictures under a title; every picture is drawn `scale` times larger. Rows may have
/// different lengths; pictures of a row are placed left to right.
pub fn grid(title: &str, rows: &[(String, Vec<Image>)], scale: usize) -> Canvas {
    let scale = scale.max(1);
    let line = LINE_HEIGHT * TEXT_SCALE + GAP;
    let label_w = rows
        .iter()
        .map(|(l, _)| text_width(l, TEXT_SCALE))
        .max()
        .unwrap_or(0)
        + 2 * GAP;
    let cell_h = rows
        .iter()
        .flat_map(|(_, r)| r.iter().map(|i| i.height))
        .max()
        .unwrap_or(0)
        * scale;
    let cell_w = rows
        .iter()
        .flat_map(|(_, r)| r.iter().map(|i| i.width))
        .max()
        .unwrap_or(0)
        * scale;
    let cols = rows.iter().map(|(_, r)| r.len()).max().unwrap_or(0);
    let width =
        (label_w + cols * (cell_w + GAP) + GAP).max(text_width(title, TEXT_SCALE) + 2 * GAP);
    let height = line + GAP + rows.len() * (cell_h + GAP);
    let mut c = Canvas::new(width, height, BACKGROUND);
    c.text(GAP, GAP, title, TEXT, TEXT_SCALE);
    for (r, (label, images)) in rows.iter().enumerate() {
        let y = line + GAP + r * (cell_h + GAP);
        c.text(
            GAP,
            y + cell_h.saturating_sub(line) / 2,
            label,
            TEXT,
            TEXT_SCALE,
        );
        for (k, img) in images.iter().enumerate() {
            c.blit(img, label_w + k * (cell_w + GAP), y, scale);
        }
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_places_pictures_in_rows_and_columns() {
        let red = Image {
            height: 4,
            width: 5,
            data: [200u8, 10, 10].repeat(20),
        };
        let rows = vec![
            ("a".to_string(), vec![red.clone(), red.clone()]),
            ("b".to_string(), vec![red.clone()]),
        ];
        let c = grid("t", &rows, 2);
        let reds = (0..c.height)
            .flat_map(|y| (0..c.width).map(move |x| (x, y)))
            .filter(|&(x, y)| c.pixel(x, y) == Some([200, 10, 10]))
            .count();
        assert_eq!(reds, 3 * 4 * 5 * 4, "three pictures of 4 x 5 at scale 2");
    }
}
