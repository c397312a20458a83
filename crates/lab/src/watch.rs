//! What running cells and jobs are doing, for a user watching the terminal: every
//! `MANIREP_PROGRESS_SECONDS` (default 60; 0 switches it off) the last line of each running
//! child's log, with how long it has run. Without it a study prints nothing between one
//! finished cell and the next, which can be many minutes.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// One running child.
#[derive(Clone)]
struct Child {
    id: String,
    log: PathBuf,
    /// A training run's `metrics.jsonl`, whose last row says more than the log while it trains.
    metrics: Option<PathBuf>,
    started: Instant,
}

/// The children running now.
#[derive(Default)]
pub struct Running {
    now: Mutex<Vec<Child>>,
    over: AtomicBool,
}

impl Running {
    /// `id` started, writing to `log` (and, if it trains, to `metrics`).
    pub fn enter(&self, id: &str, log: &Path, metrics: Option<PathBuf>) {
        let mut v = self.now.lock().expect("no panics while holding");
        v.push(Child {
            id: id.to_string(),
            log: log.to_path_buf(),
            metrics,
            started: Instant::now(),
        });
    }

    /// `id` ended.
    pub fn leave(&self, id: &str) {
        self.now
            .lock()
            .expect("no panics while holding")
            .retain(|c| c.id != id);
    }

    /// Stop [`Running::report_every`].
    pub fn finish(&self) {
        self.over.store(true, Ordering::Relaxed);
    }

    /// Until [`Running::finish`]: each period, one progress line per running child.
    pub fn report_every(&self, progress: &(dyn Fn(&str) + Sync)) {
        let Some(period) = period() else { return };
        let mut last = Instant::now();
        while !self.over.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(200));
            if last.elapsed() < period {
                continue;
            }
            last = Instant::now();
            let now = self.now.lock().expect("no panics while holding").clone();
            for c in now {
                // Whichever was written last: the metrics while it trains, the log after.
                let modified = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
                let training = c
                    .metrics
                    .as_deref()
                    .filter(|m| modified(m) >= modified(&c.log))
                    .and_then(training_line);
                let line = training
                    .or_else(|| last_line(&c.log))
                    .unwrap_or_else(|| "starting".into());
                let prefix = format!("{}: ", c.id);
                let line = line.strip_prefix(&prefix).unwrap_or(&line);
                let t = crate::schedule::duration(c.started.elapsed().as_secs_f64());
                progress(&format!("  {} ({t}): {line}", c.id));
            }
        }
    }
}

fn period() -> Option<Duration> {
    let s = std::env::var("MANIREP_PROGRESS_SECONDS")
        .ok()
        .and_then(|v| v.trim().parse::<f64>().ok())
        .unwrap_or(60.0);
    (s > 0.0).then(|| Duration::from_secs_f64(s))
}

/// "training: step 1200, loss 0.081, 174 ms/step" from the last row of a run's
/// `metrics.jsonl`, once it has one.
fn training_line(metrics: &Path) -> Option<String> {
    let row: serde_json::Value = serde_json::from_str(&last_line(metrics)?).ok()?;
    Some(format!(
        "training: step {}, loss {:.3}, {:.0} ms/step",
        row["step"].as_u64()?,
        row["loss_mean"].as_f64()?,
        row["step_ms"].as_f64()?
    ))
}

/// The last non-empty line of `log` (its final 4 KiB read).
pub fn last_line(log: &Path) -> Option<String> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = std::fs::File::open(log).ok()?;
    let len = f.metadata().ok()?.len();
    f.seek(SeekFrom::Start(len.saturating_sub(4096))).ok()?;
    let mut buf = Vec::new();
    f.read_to_end(&mut buf).ok()?;
    let text = String::from_utf8_lossy(&buf);
    text.lines()
        .rev()
        .map(str::trim)
        .find(|l| !l.is_empty() && !l.starts_with("---"))
        .map(str::to_string)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn last_line_skips_blank_lines_and_separators() {
        let dir = std::env::temp_dir().join(format!("manirep-watch-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let log = dir.join("log.txt");
        std::fs::write(&log, "step 1\nstep 2 loss 0.5\n\n--- 12 ---\n").unwrap();
        assert_eq!(last_line(&log).as_deref(), Some("step 2 loss 0.5"));
        assert_eq!(last_line(&dir.join("absent")), None);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn running_reports_only_children_that_have_not_left() {
        let r = Running::default();
        r.enter("a", Path::new("/nonexistent/a"), None);
        r.enter("b", Path::new("/nonexistent/b"), None);
        r.leave("a");
        let ids: Vec<String> = r.now.lock().unwrap().iter().map(|c| c.id.clone()).collect();
        assert_eq!(ids, ["b"]);
    }

    #[test]
    fn training_line_reads_the_last_metrics_row() {
        let dir = std::env::temp_dir().join(format!("manirep-watch-m-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let m = dir.join("metrics.jsonl");
        std::fs::write(
            &m,
            "{\"step\":50,\"loss_mean\":0.5,\"step_ms\":180.2}\n{\"step\":100,\"loss_mean\":0.25,\"step_ms\":174.6}\n",
        )
        .unwrap();
        assert_eq!(
            training_line(&m).as_deref(),
            Some("training: step 100, loss 0.250, 175 ms/step")
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
