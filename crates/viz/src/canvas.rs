//! An RGB raster with the few drawing operations the pictures need.

use manirep_data::Image;

/// An RGB image being drawn: `height * width * 3` bytes, rows top to bottom.
///
/// Every drawing call clips to the canvas, so callers may draw partly outside it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Canvas {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Interleaved RGB bytes, row-major.
    pub data: Vec<u8>,
}

impl Canvas {
    /// A canvas of the given size filled with `background`.
    pub fn new(width: usize, height: usize, background: [u8; 3]) -> Self {
        let mut data = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            data.extend_from_slice(&background);
        }
        Self {
            width,
            height,
            data,
        }
    }

    /// The colour at column `x`, row `y`; `None` outside the canvas.
    pub fn pixel(&self, x: usize, y: usize) -> Option<[u8; 3]> {
        (x < self.width && y < self.height).then(|| {
            let i = (y * self.width + x) * 3;
            [self.data[i], self.data[i + 1], self.data[i + 2]]
        })
    }

    /// Sets one pixel; ignored outside the canvas (negative coordinates included).
    pub fn set_pixel(&mut self, x: isize, y: isize, color: [u8; 3]) {
        if x < 0 || y < 0 || x as usize >= self.width || y as usize >= self.height {
            return;
        }
        let i = (y as usize * self.width + x as usize) * 3;
        self.data[i..i + 3].copy_from_slice(&color);
    }

    /// Mixes `color` into one pixel with weight `alpha` (0 keeps it, 1 replaces it); ignored
    /// outside the canvas.
    pub fn blend_pixel(&mut self, x: isize, y: isize, color: [u8; 3], alpha: f32) {
        if x < 0 || y < 0 || x as usize >= self.width || y as usize >= self.height {
            return;
        }
        let a = alpha.clamp(0.0, 1.0);
        let i = (y as usize * self.width + x as usize) * 3;
        for (d, c) in self.data[i..i + 3].iter_mut().zip(color) {
            *d = (*d as f32 * (1.0 - a) + c as f32 * a).round() as u8;
        }
    }

    /// Fills the `w` x `h` rectangle whose top-left corner is (`x`, `y`).
    pub fn fill_rect(&mut self, x: usize, y: usize, w: usize, h: usize, color: [u8; 3]) {
        let x1 = x.saturating_add(w).min(self.width);
        let y1 = y.saturating_add(h).min(self.height);
        for row in y.min(y1)..y1 {
            for col in x.min(x1)..x1 {
                let i = (row * self.width + col) * 3;
                self.data[i..i + 3].copy_from_slice(&color);
            }
        }
    }

    /// Copies `image` with its top-left corner at (`x`, `y`), each source pixel becoming a
    /// `scale` x `scale` block (nearest neighbour). A scale of 0 draws nothing.
    pub fn blit(&mut self, image: &Image, x: usize, y: usize, scale: usize) {
        assert_eq!(
            image.data.len(),
            image.height * image.width * 3,
            "image data does not match its {}x{} size",
            image.width,
            image.height
        );
        for sy in 0..image.height {
            for sx in 0..image.width {
                let i = (sy * image.width + sx) * 3;
                let c = [image.data[i], image.data[i + 1], image.data[i + 2]];
                self.fill_rect(x + sx * scale, y + sy * scale, scale, scale, c);
            }
        }
    }

    /// Draws `s` in the embedded font ([`crate::font`]) at text size `size` with its top-left
    /// corner at (`x`, `y`), anti-aliased over what is there; `'\n'` starts a new line.
    /// Returns the x just past the end of the last line drawn.
    pub fn text(&mut self, x: usize, y: usize, s: &str, color: [u8; 3], size: usize) -> usize {
        crate::font::draw(self, x, y, s, color, size)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blit_upscales_by_nearest_neighbour_and_clips() {
        let mut img = Image::new(1, 2);
        img.data = vec![10, 20, 30, 40, 50, 60];
        let mut c = Canvas::new(5, 3, [0, 0, 0]);
        c.blit(&img, 1, 1, 2);
        assert_eq!(c.pixel(0, 1), Some([0, 0, 0]));
        assert_eq!(c.pixel(1, 1), Some([10, 20, 30]));
        assert_eq!(c.pixel(2, 2), Some([10, 20, 30]));
        assert_eq!(c.pixel(3, 1), Some([40, 50, 60]));
        assert_eq!(c.pixel(4, 2), Some([40, 50, 60]));
        assert_eq!(c.pixel(1, 0), Some([0, 0, 0]));
        assert_eq!(c.pixel(5, 0), None);
    }

    #[test]
    fn blend_mixes_by_weight_and_clips() {
        let mut c = Canvas::new(2, 1, [0, 0, 0]);
        c.blend_pixel(0, 0, [200, 100, 0], 0.5);
        assert_eq!(c.pixel(0, 0), Some([100, 50, 0]));
        c.blend_pixel(-1, 0, [255, 255, 255], 1.0);
        c.blend_pixel(5, 0, [255, 255, 255], 1.0);
        assert_eq!(c.pixel(1, 0), Some([0, 0, 0]));
    }
}
