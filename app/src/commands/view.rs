//! `slotscope view FILE.rrd`: opens a recording in the venv's Rerun viewer (rerun-sdk
//! 0.36.3), natively, or with `--web` in Rerun's web viewer served over HTTP from this
//! machine (its assets ship with the SDK: no network), for a browser elsewhere — e.g. over
//! `ssh -L PORT:localhost:PORT` from a machine with a display.

use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::PathBuf;
use std::process::{Command, ExitCode};

#[derive(Args, Debug)]
pub struct ViewArgs {
    /// A recording (`record`, `replay`, `eval`'s failures.rrd).
    pub file: PathBuf,
    /// Serve the web viewer over HTTP instead of opening a window.
    #[arg(long)]
    pub web: bool,
    /// The web viewer's HTTP port (`--web`); the recording's gRPC port is the next one.
    #[arg(long, default_value_t = 9090, requires = "web")]
    pub port: u16,
    /// Listen on every interface instead of this machine only (`--web`).
    #[arg(long, requires = "web")]
    pub public: bool,
}

pub fn run(args: &ViewArgs) -> Result<ExitCode> {
    if !args.file.is_file() {
        bail!(
            "{}: no such recording (make one with `slotscope record --out FILE.rrd`)",
            args.file.display()
        );
    }
    let exe = crate::sim::python::venv_dir().join("bin/rerun");
    if !exe.is_file() {
        bail!(
            "no Rerun viewer at {}: run `bash scripts/setup.sh` (it installs rerun-sdk==0.36.3)",
            exe.display()
        );
    }
    let mut cmd = Command::new(&exe);
    cmd.arg(&args.file);
    if args.web {
        let grpc = args
            .port
            .checked_add(1)
            .context("--port 65535 leaves no port for gRPC")?;
        let host = if args.public { "0.0.0.0" } else { "127.0.0.1" };
        cmd.args(["--serve-web", "--bind", host])
            .args(["--web-viewer-port", &args.port.to_string()])
            .args(["--port", &grpc.to_string()]);
        println!(
            "view: serving {} at http://{host}:{}/?url=rerun%2Bhttp%3A%2F%2F{host}%3A{grpc}%2Fproxy (Ctrl-C stops)",
            args.file.display(),
            args.port
        );
    }
    let status = cmd
        .status()
        .with_context(|| format!("cannot start {}", exe.display()))?;
    Ok(match status.code() {
        Some(0) => ExitCode::SUCCESS,
        _ if !status.success() && status.code().is_none() => {
            ExitCode::from(crate::args::EXIT_INTERRUPTED)
        }
        Some(c) => ExitCode::from(c as u8),
        None => ExitCode::FAILURE,
    })
}
