//! Long-lived Blender workers: `python scripts/render.py -- --worker` reads one job path per
//! line on stdin and answers one `@result {json}` line per job on stdout (other stdout
//! lines are Blender's own chatter and are skipped). A worker that dies fails its current
//! job, with its exit status and the last lines it wrote on stderr, and is restarted for
//! the next one.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result, bail};

/// One Blender process.
pub struct Worker {
    python: PathBuf,
    script: PathBuf,
    child: Option<(Child, ChildStdin, BufReader<ChildStdout>)>,
    /// The last [`STDERR_LINES`] lines the process wrote on stderr.
    stderr: Arc<Mutex<VecDeque<String>>>,
}

/// How many of a worker's last stderr lines a failure quotes.
const STDERR_LINES: usize = 8;

impl Worker {
    /// A worker that starts its process on the first job.
    pub fn new(python: &Path, script: &Path) -> Self {
        Self {
            python: python.to_path_buf(),
            script: script.to_path_buf(),
            child: None,
            stderr: Arc::default(),
        }
    }

    fn start(&mut self) -> Result<()> {
        let mut child = Command::new(&self.python)
            .arg(&self.script)
            .arg("--")
            .arg("--worker")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("cannot start {}", self.python.display()))?;
        let stderr = BufReader::new(child.stderr.take().context("worker stderr")?);
        let tail = self.stderr.clone();
        tail.lock().expect("stderr tail").clear();
        std::thread::spawn(move || {
            for line in stderr.lines().map_while(Result::ok) {
                let mut t = tail.lock().expect("stderr tail");
                if t.len() == STDERR_LINES {
                    t.pop_front();
                }
                t.push_back(line);
            }
        });
        let stdin = child.stdin.take().context("worker stdin")?;
        let stdout = BufReader::new(child.stdout.take().context("worker stdout")?);
        self.child = Some((child, stdin, stdout));
        Ok(())
    }

    /// Renders one job; the result line as JSON. Errors when the process dies.
    pub fn render(&mut self, job: &Path) -> Result<serde_json::Value> {
        if self.child.is_none() {
            self.start()?;
        }
        let (_, stdin, stdout) = self.child.as_mut().expect("started");
        let sent = writeln!(stdin, "{}", job.display()).and_then(|()| stdin.flush());
        if let Err(e) = sent {
            let why = self.died();
            bail!("Blender worker exited before taking the job ({e}; {why})");
        }
        let mut line = String::new();
        loop {
            line.clear();
            let n = stdout.read_line(&mut line).unwrap_or(0);
            if n == 0 {
                let why = self.died();
                bail!("Blender worker exited while rendering ({why})");
            }
            if let Some(json) = line.strip_prefix("@result ") {
                return serde_json::from_str(json.trim()).context("malformed worker result");
            }
        }
    }

    /// Ends the process (closing stdin ends the worker loop).
    pub fn stop(&mut self) -> Option<ExitStatus> {
        let (mut child, stdin, _) = self.child.take()?;
        drop(stdin);
        child.wait().ok()
    }

    /// Reaps a process that ended on its own, and says how: its exit status and the last
    /// lines it wrote on stderr (a Python error, Blender's own message).
    fn died(&mut self) -> String {
        let status = match self.stop() {
            Some(s) => s.to_string(),
            None => "exit status unknown".into(),
        };
        // The stderr reader may still hold the last lines for a moment.
        std::thread::sleep(std::time::Duration::from_millis(100));
        let tail: Vec<String> = self
            .stderr
            .lock()
            .expect("stderr tail")
            .iter()
            .cloned()
            .collect();
        if tail.is_empty() {
            format!("{status}, nothing on stderr: a crash, out of memory, or not Blender's Python")
        } else {
            format!("{status}; its stderr ended with: {}", tail.join(" | "))
        }
    }
}

/// The names of the Cycles devices of backend `kind` (`CUDA`, `OPTIX`) that Blender finds
/// on this machine (`script -- --devices KIND`): empty where there are none, with
/// Blender's reason where it has one (a backend it was built without).
pub fn cycles_devices(
    python: &Path,
    script: &Path,
    kind: &str,
) -> Result<(Vec<String>, Option<String>)> {
    let out = Command::new(python)
        .arg(script)
        .args(["--", "--devices", kind])
        .stdin(Stdio::null())
        .stderr(Stdio::null())
        .output()
        .with_context(|| format!("cannot start {}", python.display()))?;
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .find_map(|l| l.strip_prefix("@result "))
        .with_context(|| {
            format!(
                "{} {} -- --devices {kind} gave no answer (status {})",
                python.display(),
                script.display(),
                out.status
            )
        })?;
    #[derive(serde::Deserialize)]
    struct Answer {
        devices: Vec<String>,
        error: Option<String>,
    }
    let a: Answer = serde_json::from_str(line.trim()).context("malformed device list")?;
    Ok((a.devices, a.error))
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.stop();
    }
}
