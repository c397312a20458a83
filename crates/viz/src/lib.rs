//! Pictures of manirep: turns camera frames, instance-id maps, binary masks and optical flow
//! into RGB canvases and writes them as PNG files that a person can open; draws line charts
//! (study curves) as PNG and SVG.
//!
//! Owns: the [`Canvas`] (an RGB raster with rectangles, nearest-neighbour blits and
//! anti-aliased text), the embedded typeface ([`font`]), the charts drawn with plotters
//! ([`Chart`]), the colour codes for flow ([`flow_color`]) and instance ids
//! ([`id_color`]), the [`filmstrip`] layout and atomic PNG writing ([`write_png`]).
//! Must not know: environments, models or stores. Callers hand in plain
//! [`manirep_data::Image`]s and per-pixel slices; nothing here reads episodes or runs policies.

mod canvas;
mod chart;
mod color;
mod film;
pub mod font;
mod grid;
mod png_io;

pub use canvas::Canvas;
pub use chart::{Chart, Point, Series, Style};
pub use color::{flow_color, id_color};
pub use film::{FilmFrame, FilmOptions, filmstrip};
pub use font::{LINE_HEIGHT, text_width};
pub use grid::grid;
pub use png_io::write_png;
