//! What running cells and jobs are doing, for a user watching the terminal: every
//! `MANIREP_PROGRESS_SECONDS` (default 60; 0 switches it off) the last line of each running
//! child's log, with how long it has run. Without it a study prints nothing between one
//! finished cell and the next, which can be many minutes.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The children running now: id, log file, start.
#[derive(Default)]
pub struct Running {
    now: Mutex<Vec<(String, PathBuf, Instant)>>,
    over: AtomicBool,
}

impl Running {
    /// `id` started, writing to `log`.
    pub fn enter(&self, id: &str, log: &Path) {
        let mut v = self.now.lock().expect("no panics while holding");
        v.push((id.to_string(), log.to_path_buf(), Instant::now()));
    }

    /// `id` ended.
    pub fn leave(&self, id: &str) {
        self.now
            .lock()
            .expect("no panics while holding")
            .retain(|(i, _, _)| i != id);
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
            for (id, log, started) in now {
                let line = last_line(&log).unwrap_or_else(|| "starting".into());
                let prefix = format!("{id}: ");
                let line = line.strip_prefix(&prefix).unwrap_or(&line);
                let t = crate::schedule::duration(started.elapsed().as_secs_f64());
                progress(&format!("  {id} ({t}): {line}"));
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
        r.enter("a", Path::new("/nonexistent/a"));
        r.enter("b", Path::new("/nonexistent/b"));
        r.leave("a");
        let ids: Vec<String> = r.now.lock().unwrap().iter().map(|x| x.0.clone()).collect();
        assert_eq!(ids, ["b"]);
    }
}
