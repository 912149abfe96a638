//! A PyTorch timing server (`tests/reference/<script> --serve`): one timed step per request,
//! so a benchmark alternates its own steps with PyTorch's and both see the same machine load
//! (this VM's speed drifts by ±30 % over a minute). The protocol: one line `{"ready": …,
//! "_torch": version}`, then a request line on stdin answered by `{"ms": …}`.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

pub struct TorchServer {
    script: &'static str,
    child: std::process::Child,
    stdin: std::process::ChildStdin,
    stdout: std::io::BufReader<std::process::ChildStdout>,
    /// PyTorch's version, from the ready line.
    pub torch: String,
}

impl TorchServer {
    pub fn start(script: &'static str, args: &[String]) -> Result<TorchServer> {
        let mut child = Command::new(python())
            .arg(reference_dir().join(script))
            .arg("--serve")
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| format!("running tests/reference/{script}"))?;
        let stdin = child.stdin.take().expect("piped");
        let stdout = std::io::BufReader::new(child.stdout.take().expect("piped"));
        let mut s = TorchServer {
            script,
            child,
            stdin,
            stdout,
            torch: String::new(),
        };
        let ready = s.reply()?;
        s.torch = ready["_torch"].as_str().unwrap_or("?").to_owned();
        Ok(s)
    }

    fn reply(&mut self) -> Result<serde_json::Value> {
        use std::io::BufRead;
        let mut line = String::new();
        self.stdout.read_line(&mut line)?;
        if line.is_empty() {
            let status = self.child.wait()?;
            bail!(
                "tests/reference/{} --serve exited ({status}); its traceback is above",
                self.script
            );
        }
        serde_json::from_str(&line).with_context(|| format!("{} answered {line:?}", self.script))
    }

    /// PyTorch's time for one step of `request`, in milliseconds.
    pub fn step(&mut self, request: &str) -> Result<f64> {
        use std::io::Write;
        writeln!(self.stdin, "{request}")?;
        self.stdin.flush()?;
        let script = self.script;
        self.reply()?["ms"]
            .as_f64()
            .with_context(|| format!("{script}: a reply without ms"))
    }

    pub fn finish(self) -> Result<()> {
        let TorchServer {
            mut child, stdin, ..
        } = self;
        drop(stdin);
        child.wait()?;
        Ok(())
    }
}

pub use slotscope_core::evaluation::median;

/// `tests/reference` of the checkout.
pub fn reference_dir() -> PathBuf {
    crate::assets::path("tests/reference")
}

/// The venv's Python, with PyTorch.
pub fn python() -> PathBuf {
    crate::sim::python::venv_dir().join("bin/python")
}

/// The fixture folder with a checkpoint and the two benchmark images.
pub fn fixtures(weights: Option<&Path>) -> Result<(PathBuf, PathBuf)> {
    let dir = std::env::temp_dir().join("slotscope-bench-encoder");
    let ckpt = dir.join("checkpoint.pt.tar");
    if !dir.join("a.png").is_file() || (weights.is_none() && !ckpt.is_file()) {
        eprintln!(
            "generating seeded weights and images in {} (tests/reference/encoders.py)",
            dir.display()
        );
        let o = Command::new(python())
            .arg(reference_dir().join("encoders.py"))
            .arg("--out")
            .arg(&dir)
            .output()
            .with_context(|| format!("running {}", python().display()))?;
        if !o.status.success() {
            bail!(
                "tests/reference/encoders.py failed:\n{}",
                String::from_utf8_lossy(&o.stderr)
            );
        }
    }
    Ok((dir.clone(), weights.map(Path::to_path_buf).unwrap_or(ckpt)))
}
