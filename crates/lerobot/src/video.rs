//! Camera videos through FFmpeg's `ffmpeg` and `ffprobe` programs: decoding frames at given
//! timestamps (import) and encoding frames as LeRobot does, AV1 through SVT-AV1 (export).
//!
//! The programs are found on `PATH`, or in the directory `MANIREP_FFMPEG_DIR` names.
//! Decoding streams the file once, front to back: an importer asks for frames in increasing
//! time, as episodes lie one after another in a LeRobot video, and a request for an earlier
//! frame restarts the decoder.

use std::io::{BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::thread::JoinHandle;

use anyhow::{Context, Result, bail};

/// The FFmpeg program `name` (`ffmpeg`, `ffprobe`): in `MANIREP_FFMPEG_DIR` if set, else on
/// `PATH`.
pub fn ffmpeg_program(name: &str) -> PathBuf {
    match std::env::var_os("MANIREP_FFMPEG_DIR") {
        Some(dir) => Path::new(&dir).join(name),
        None => PathBuf::from(name),
    }
}

fn spawn_error(name: &str, e: std::io::Error) -> anyhow::Error {
    anyhow::anyhow!(
        "cannot run {} ({e}): LeRobot videos need FFmpeg (Debian and Ubuntu: `apt install \
         ffmpeg`; or set MANIREP_FFMPEG_DIR to the directory of ffmpeg and ffprobe)",
        ffmpeg_program(name).display()
    )
}

/// Runs ffprobe and returns its standard output.
fn probe(path: &Path, args: &[&str]) -> Result<String> {
    let out = Command::new(ffmpeg_program("ffprobe"))
        .args(["-v", "error", "-select_streams", "v:0"])
        .args(args)
        .arg(path)
        .output()
        .map_err(|e| spawn_error("ffprobe", e))?;
    if !out.status.success() {
        bail!(
            "{}: ffprobe cannot read it: {}",
            path.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Frames of one video file, decoded to RGB on request.
pub struct VideoReader {
    path: PathBuf,
    width: usize,
    height: usize,
    /// Presentation times of the frames, seconds, ascending.
    pts: Vec<f64>,
    decoder: Option<(Child, BufReader<ChildStdout>)>,
    /// The index of the frame the decoder delivers next.
    next: usize,
}

impl VideoReader {
    /// Opens `path`, whose frames must be `height` x `width`.
    pub fn open(path: &Path, height: usize, width: usize) -> Result<VideoReader> {
        if !path.is_file() {
            bail!("{}: no such video file", path.display());
        }
        let size = probe(
            path,
            &["-show_entries", "stream=width,height", "-of", "csv=p=0"],
        )?;
        let dims: Vec<usize> = size
            .trim()
            .split(',')
            .filter_map(|s| s.trim().parse().ok())
            .collect();
        if dims != [width, height] {
            bail!(
                "{}: frames of {} pixels, info.json says {width}x{height}",
                path.display(),
                size.trim()
            );
        }
        // Packets carry the presentation times without decoding; sorted, they are the frames'.
        let listing = probe(
            path,
            &["-show_entries", "packet=pts_time", "-of", "csv=p=0"],
        )?;
        let mut pts = Vec::new();
        for line in listing.lines().map(str::trim).filter(|l| !l.is_empty()) {
            let t: f64 = line.trim_end_matches(',').parse().with_context(|| {
                format!("{}: a packet without a timestamp ({line})", path.display())
            })?;
            pts.push(t);
        }
        pts.sort_by(f64::total_cmp);
        Ok(VideoReader {
            path: path.to_path_buf(),
            width,
            height,
            pts,
            decoder: None,
            next: 0,
        })
    }

    /// The frame shown at `t` seconds (within `tolerance`), H x W x 3 bytes.
    pub fn frame_at(&mut self, t: f64, tolerance: f64) -> Result<Vec<u8>> {
        let k = self.nearest(t);
        let found = self.pts.get(k).copied();
        match found {
            Some(p) if (p - t).abs() <= tolerance => {}
            _ => bail!(
                "{}: no frame at {t:.4} s (nearest {}; tolerance {tolerance} s)",
                self.path.display(),
                found.map_or("none".into(), |p| format!("{p:.4} s"))
            ),
        }
        if self.decoder.is_none() || k < self.next {
            self.restart()?;
        }
        let mut frame = vec![0u8; self.width * self.height * 3];
        while self.next <= k {
            let (_, out) = self.decoder.as_mut().expect("started above");
            out.read_exact(&mut frame).with_context(|| {
                format!(
                    "{}: ffmpeg decoded {} frames, ffprobe lists {}",
                    self.path.display(),
                    self.next,
                    self.pts.len()
                )
            })?;
            self.next += 1;
        }
        Ok(frame)
    }

    fn nearest(&self, t: f64) -> usize {
        let i = self.pts.partition_point(|&p| p < t);
        if i > 0 && (i == self.pts.len() || (t - self.pts[i - 1]) <= (self.pts[i] - t)) {
            i - 1
        } else {
            i
        }
    }

    fn restart(&mut self) -> Result<()> {
        self.stop();
        let mut child = Command::new(ffmpeg_program("ffmpeg"))
            .args(["-v", "error", "-nostdin", "-i"])
            .arg(&self.path)
            .args(["-map", "0:v:0", "-vsync", "passthrough"])
            .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .map_err(|e| spawn_error("ffmpeg", e))?;
        let out = BufReader::with_capacity(1 << 20, child.stdout.take().expect("piped"));
        self.decoder = Some((child, out));
        self.next = 0;
        Ok(())
    }

    fn stop(&mut self) {
        if let Some((mut child, _)) = self.decoder.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

impl Drop for VideoReader {
    fn drop(&mut self) {
        self.stop();
    }
}

/// The encoder settings LeRobot records with (`encode_video_frames`): AV1 through SVT-AV1,
/// 4:2:0, a key frame every 2 frames (fast random access), CRF 30.
pub const CODEC: &str = "av1";
pub const PIX_FMT: &str = "yuv420p";
const ENCODER_ARGS: [&str; 8] = [
    "-c:v",
    "libsvtav1",
    "-pix_fmt",
    PIX_FMT,
    "-g",
    "2",
    "-crf",
    "30",
];
/// SVT-AV1 refuses smaller frames.
pub const MIN_SIDE: usize = 64;

/// One camera's frames being encoded into a video file.
pub struct VideoWriter {
    path: PathBuf,
    child: Child,
    input: Option<ChildStdin>,
    errors: Option<JoinHandle<String>>,
    frame_bytes: usize,
    pub frames: usize,
}

impl VideoWriter {
    pub fn create(path: &Path, height: usize, width: usize, fps: f64) -> Result<VideoWriter> {
        if height < MIN_SIDE || width < MIN_SIDE {
            bail!(
                "frames of {width}x{height} pixels: the AV1 encoder takes {MIN_SIDE}x{MIN_SIDE} and \
                 more; export them as images (--images)"
            );
        }
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("{}: cannot create", dir.display()))?;
        }
        let mut child = Command::new(ffmpeg_program("ffmpeg"))
            .args(["-v", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24"])
            .args(["-s", &format!("{width}x{height}"), "-r", &fps.to_string()])
            .args(["-i", "-"])
            .args(ENCODER_ARGS)
            .args(["-f", "mp4"])
            .arg(path)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| spawn_error("ffmpeg", e))?;
        let input = child.stdin.take();
        let mut stderr = child.stderr.take().expect("piped");
        let errors = std::thread::spawn(move || {
            let mut s = String::new();
            let _ = stderr.read_to_string(&mut s);
            s
        });
        Ok(VideoWriter {
            path: path.to_path_buf(),
            child,
            input,
            errors: Some(errors),
            frame_bytes: width * height * 3,
            frames: 0,
        })
    }

    pub fn push(&mut self, frame: &[u8]) -> Result<()> {
        assert_eq!(frame.len(), self.frame_bytes, "frame of the wrong size");
        let input = self.input.as_mut().expect("open until finish");
        if input.write_all(frame).is_err() {
            return Err(self.failure());
        }
        self.frames += 1;
        Ok(())
    }

    /// Bytes the file holds so far.
    pub fn bytes(&self) -> u64 {
        std::fs::metadata(&self.path).map_or(0, |m| m.len())
    }

    pub fn finish(mut self) -> Result<()> {
        drop(self.input.take());
        let status = self.child.wait().context("waiting for ffmpeg")?;
        if !status.success() {
            return Err(self.failure());
        }
        Ok(())
    }

    fn failure(&mut self) -> anyhow::Error {
        drop(self.input.take());
        let _ = self.child.wait();
        let log = self
            .errors
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        let last = log
            .lines()
            .rfind(|l| !l.starts_with("Svt[info]"))
            .unwrap_or("")
            .to_string();
        anyhow::anyhow!("{}: ffmpeg failed to encode: {last}", self.path.display())
    }
}

impl Drop for VideoWriter {
    fn drop(&mut self) {
        if self.input.is_some() {
            drop(self.input.take());
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
