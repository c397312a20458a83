//! Writing a canvas as a PNG file.

use std::fs::{self, File};
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

use crate::canvas::Canvas;

/// Writes `canvas` as an 8-bit RGB PNG at `path`, atomically: the bytes go to a temporary file
/// beside `path`, which is then renamed over it, so a reader never sees a half-written image.
/// Errors name `path`; on failure no temporary file is left behind.
pub fn write_png(path: &Path, canvas: &Canvas) -> Result<()> {
    if canvas.data.len() != canvas.width * canvas.height * 3 {
        bail!(
            "cannot write {}: canvas data has {} bytes, a {}x{} RGB image needs {}",
            path.display(),
            canvas.data.len(),
            canvas.width,
            canvas.height,
            canvas.width * canvas.height * 3
        );
    }
    if canvas.width == 0 || canvas.height == 0 {
        bail!(
            "cannot write {}: a PNG needs at least one pixel, the canvas is {}x{}",
            path.display(),
            canvas.width,
            canvas.height
        );
    }
    let tmp = temp_path(path)?;
    let written = encode(&tmp, canvas).and_then(|()| {
        fs::rename(&tmp, path).with_context(|| format!("renaming {}", tmp.display()))
    });
    if written.is_err() {
        // The temporary file may not exist (e.g. its directory is missing); nothing to undo then.
        let _ = fs::remove_file(&tmp);
    }
    written.with_context(|| format!("writing PNG {}", path.display()))
}

/// `dir/.name.PID.tmp` next to `path`.
fn temp_path(path: &Path) -> Result<PathBuf> {
    let name = path
        .file_name()
        .with_context(|| format!("writing PNG {}: the path has no file name", path.display()))?;
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(name);
    tmp_name.push(format!(".{}.tmp", std::process::id()));
    Ok(path.with_file_name(tmp_name))
}

fn encode(tmp: &Path, canvas: &Canvas) -> Result<()> {
    let file = File::create(tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let mut out = BufWriter::new(file);
    let width = u32::try_from(canvas.width).context("canvas too wide for PNG")?;
    let height = u32::try_from(canvas.height).context("canvas too tall for PNG")?;
    let mut encoder = png::Encoder::new(&mut out, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(&canvas.data)?;
    writer.finish()?;
    let file = out.into_inner().map_err(|e| e.into_error())?;
    file.sync_all()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::BufReader;

    fn sample() -> Canvas {
        let mut c = Canvas::new(7, 3, [1, 2, 3]);
        for (i, b) in c.data.iter_mut().enumerate() {
            *b = (i * 11 % 256) as u8;
        }
        c
    }

    #[test]
    fn written_png_decodes_to_the_same_pixels() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("strip.png");
        let canvas = sample();
        write_png(&path, &canvas).unwrap();
        // Overwriting an existing file works too.
        write_png(&path, &canvas).unwrap();

        let decoder = png::Decoder::new(BufReader::new(File::open(&path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width as usize, info.height as usize), (7, 3));
        assert_eq!(info.color_type, png::ColorType::Rgb);
        assert_eq!(info.bit_depth, png::BitDepth::Eight);
        assert_eq!(&buf[..info.buffer_size()], &canvas.data[..]);

        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("strip.png")]);
    }

    #[test]
    fn missing_directory_is_an_error_naming_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("no_such_dir").join("strip.png");
        let err = write_png(&path, &sample()).unwrap_err();
        let msg = format!("{err:#}");
        assert!(msg.contains(&path.display().to_string()), "{msg}");
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn failed_rename_leaves_no_temp_file() {
        // The target is a directory, so the rename over it fails after the temp file exists.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("taken");
        fs::create_dir(&path).unwrap();
        fs::write(path.join("keep"), b"x").unwrap();
        let err = write_png(&path, &sample()).unwrap_err();
        assert!(format!("{err:#}").contains(&path.display().to_string()));
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("taken")]);
    }

    #[test]
    fn mismatched_canvas_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.png");
        let mut c = sample();
        c.data.pop();
        assert!(write_png(&path, &c).is_err());
        assert!(!path.exists());
    }
}
