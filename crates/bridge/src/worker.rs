//! One worker process: spawn, request/reply with timeouts, the tail of its stderr for error
//! messages, and kill. A worker that dies or times out is dead for good; whoever owns it
//! decides whether to start another ([`crate::RemoteEnv`] does, and replays its episode).

use crate::protocol::{Message, VERSION};
use serde_json::json;
use std::collections::VecDeque;
use std::fmt;
use std::io::{BufRead, BufReader, BufWriter};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{Receiver, RecvTimeoutError, channel};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Lines of stderr kept for error messages.
const TAIL_LINES: usize = 200;
/// Lines of stderr quoted in an error.
const QUOTED_LINES: usize = 12;

/// How to start a worker.
#[derive(Clone, Debug)]
pub struct WorkerSpec {
    /// The Python interpreter.
    pub python: PathBuf,
    /// Extra environment variables (PYTHONPATH for the worker package is added).
    pub env: Vec<(String, String)>,
    /// How long the interpreter may take to start and say hello.
    pub start_timeout: Duration,
}

/// Why a request got no usable reply.
#[derive(Clone, Debug, PartialEq)]
pub enum WorkerError {
    /// The process could not be started.
    Spawn(String),
    /// The process ended (or closed its pipes) before replying.
    Died { cmd: String, stderr: String },
    /// No reply within the timeout; the process was killed.
    Timeout {
        cmd: String,
        seconds: f64,
        stderr: String,
    },
    /// The stream broke the protocol; the process was killed.
    Protocol { cmd: String, detail: String },
    /// The worker ran the command and reported an error (it lives on).
    Remote {
        cmd: String,
        error: String,
        traceback: String,
    },
}

impl WorkerError {
    /// Whether the worker process is gone (a restart may help), as opposed to a command error.
    pub fn is_fatal(&self) -> bool {
        !matches!(self, WorkerError::Remote { .. })
    }
}

impl fmt::Display for WorkerError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let tail = |s: &str| {
            if s.is_empty() {
                String::from(" (stderr empty)")
            } else {
                format!("; stderr tail:\n{s}")
            }
        };
        match self {
            WorkerError::Spawn(e) => write!(f, "cannot start the worker: {e}"),
            WorkerError::Died { cmd, stderr } => {
                write!(f, "worker died during '{cmd}'{}", tail(stderr))
            }
            WorkerError::Timeout {
                cmd,
                seconds,
                stderr,
            } => write!(
                f,
                "worker gave no reply to '{cmd}' within {seconds:.0} s and was killed{}",
                tail(stderr)
            ),
            WorkerError::Protocol { cmd, detail } => {
                write!(f, "worker broke the protocol on '{cmd}': {detail}")
            }
            WorkerError::Remote { cmd, error, .. } => write!(f, "worker '{cmd}' failed: {error}"),
        }
    }
}

impl std::error::Error for WorkerError {}

#[derive(Default)]
struct Tail(VecDeque<String>);

impl Tail {
    fn quote(&self) -> String {
        let skip = self.0.len().saturating_sub(QUOTED_LINES);
        self.0
            .iter()
            .skip(skip)
            .cloned()
            .collect::<Vec<_>>()
            .join("\n")
    }
}

/// A running worker process.
pub struct Worker {
    child: Child,
    stdin: Option<BufWriter<ChildStdin>>,
    replies: Receiver<std::io::Result<Option<Message>>>,
    stderr: Arc<Mutex<Tail>>,
    /// The worker's hello (protocol and package versions).
    pub hello: Message,
    alive: bool,
}

impl Worker {
    /// Starts `python -m manirep_worker` with the embedded worker package on its path and
    /// waits for its hello.
    pub fn spawn(spec: &WorkerSpec) -> Result<Worker, WorkerError> {
        let package = crate::python::worker_package().map_err(WorkerError::Spawn)?;
        let mut cmd = Command::new(&spec.python);
        cmd.args(["-u", "-m", "manirep_worker"])
            .env("PYTHONPATH", &package)
            .env("PYTHONDONTWRITEBYTECODE", "1")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        for (k, v) in &spec.env {
            cmd.env(k, v);
        }
        let mut child = cmd
            .spawn()
            .map_err(|e| WorkerError::Spawn(format!("{}: {e}", spec.python.display())))?;
        let stdin = BufWriter::new(child.stdin.take().expect("piped"));
        let stdout = child.stdout.take().expect("piped");
        let stderr_pipe = child.stderr.take().expect("piped");

        let stderr = Arc::new(Mutex::new(Tail::default()));
        let sink = stderr.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr_pipe).lines() {
                let Ok(line) = line else { break };
                let mut tail = sink.lock().expect("stderr tail");
                if tail.0.len() == TAIL_LINES {
                    tail.0.pop_front();
                }
                tail.0.push_back(line);
            }
        });
        let (tx, replies) = channel();
        std::thread::spawn(move || {
            let mut reader = BufReader::with_capacity(1 << 20, stdout);
            loop {
                let msg = Message::read_from(&mut reader);
                let end = !matches!(msg, Ok(Some(_)));
                if tx.send(msg).is_err() || end {
                    break;
                }
            }
        });
        let mut worker = Worker {
            child,
            stdin: Some(stdin),
            replies,
            stderr,
            hello: Message::default(),
            alive: true,
        };
        worker.hello = worker.receive("hello", spec.start_timeout)?;
        let version = worker.hello.get("protocol").and_then(|v| v.as_u64());
        if version != Some(VERSION) {
            worker.kill();
            return Err(WorkerError::Protocol {
                cmd: "hello".into(),
                detail: format!("worker speaks protocol {version:?}, manirep speaks {VERSION}"),
            });
        }
        Ok(worker)
    }

    /// Whether the process is believed alive (no death, timeout or protocol error seen).
    pub fn is_alive(&self) -> bool {
        self.alive
    }

    /// The last lines the worker wrote to stderr.
    pub fn stderr_tail(&self) -> String {
        self.stderr.lock().expect("stderr tail").quote()
    }

    /// Sends `request` and waits up to `timeout` for its reply.
    pub fn call(&mut self, request: &Message, timeout: Duration) -> Result<Message, WorkerError> {
        let cmd = request
            .get("cmd")
            .and_then(|c| c.as_str())
            .unwrap_or("?")
            .to_string();
        if !self.alive {
            return Err(self.died(&cmd));
        }
        let stdin = self.stdin.as_mut().expect("stdin open while alive");
        if request.write_to(stdin).is_err() {
            return Err(self.died(&cmd));
        }
        self.receive(&cmd, timeout)
    }

    /// A request with header fields only.
    pub fn command(
        &mut self,
        cmd: &str,
        fields: serde_json::Value,
        timeout: Duration,
    ) -> Result<Message, WorkerError> {
        self.call(&Message::command(cmd, fields), timeout)
    }

    fn receive(&mut self, cmd: &str, timeout: Duration) -> Result<Message, WorkerError> {
        match self.replies.recv_timeout(timeout) {
            Ok(Ok(Some(reply))) => {
                if reply.get("ok").and_then(|v| v.as_bool()) == Some(true) {
                    Ok(reply)
                } else {
                    let text = |k: &str| {
                        reply
                            .get(k)
                            .and_then(|v| v.as_str())
                            .unwrap_or("")
                            .to_string()
                    };
                    Err(WorkerError::Remote {
                        cmd: cmd.to_string(),
                        error: text("error"),
                        traceback: text("traceback"),
                    })
                }
            }
            Ok(Ok(None)) | Err(RecvTimeoutError::Disconnected) => Err(self.died(cmd)),
            Ok(Err(e)) => {
                // A truncated message is the worker dying mid-reply; anything else is garbage.
                let died = e.kind() == std::io::ErrorKind::UnexpectedEof;
                if died {
                    return Err(self.died(cmd));
                }
                self.kill();
                Err(WorkerError::Protocol {
                    cmd: cmd.to_string(),
                    detail: e.to_string(),
                })
            }
            Err(RecvTimeoutError::Timeout) => {
                self.kill();
                Err(WorkerError::Timeout {
                    cmd: cmd.to_string(),
                    seconds: timeout.as_secs_f64(),
                    stderr: self.stderr_tail(),
                })
            }
        }
    }

    fn died(&mut self, cmd: &str) -> WorkerError {
        // A closed pipe usually means the process is exiting: give it a moment to, so that
        // its exit status and last stderr lines make it into the message.
        let deadline = std::time::Instant::now() + Duration::from_millis(500);
        while matches!(self.child.try_wait(), Ok(None)) && std::time::Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
        self.kill();
        std::thread::sleep(Duration::from_millis(20));
        let status = self
            .child
            .try_wait()
            .ok()
            .flatten()
            .map_or(String::new(), |s| format!("worker {s}\n"));
        WorkerError::Died {
            cmd: cmd.to_string(),
            stderr: format!("{status}{}", self.stderr_tail()).trim().to_string(),
        }
    }

    /// Kills the process (idempotent).
    pub fn kill(&mut self) {
        self.alive = false;
        self.stdin = None;
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Asks the worker to close its environment and exit; kills it if it does not.
    pub fn close(mut self) {
        if self.alive {
            let _ = self.command("close", json!({}), Duration::from_secs(10));
        }
        self.kill();
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.kill();
    }
}
