//! `slotscope view FILE.rrd`: opens a recording in the venv's Rerun viewer (rerun-sdk
//! 0.36.3), natively, or with `--web` in Rerun's web viewer served over HTTP from this
//! machine (its assets ship with the SDK: no network), for a browser elsewhere — e.g. over
//! `ssh -L PORT:localhost:PORT` from a machine with a display.

use anyhow::{bail, Result};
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
    let exe = crate::sim::python::rerun_exe();
    if !exe.is_file() {
        bail!(
            "no Rerun viewer at {}: run `bash scripts/setup.sh` (it installs rerun-sdk==0.36.3)",
            exe.display()
        );
    }
    let mut cmd = Command::new(&exe);
    cmd.arg(&args.file);
    if args.web {
        let web = crate::recording::WebViewer::new(args.port, args.public)?;
        cmd.args(web.args());
        println!(
            "view: serving {} at {} (Ctrl-C stops)",
            args.file.display(),
            web.url()
        );
    }
    // The viewer replaces this process: its exit status is the command's, and stopping
    // the command (Ctrl-C, a kill) stops the viewer.
    use std::os::unix::process::CommandExt;
    let err = cmd.exec();
    Err(anyhow::Error::new(err).context(format!("cannot start {}", exe.display())))
}
