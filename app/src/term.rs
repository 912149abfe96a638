//! The terminal side of long work: one progress style, one table style, one Ctrl-C handler,
//! and the episode table printed at the end.

use anyhow::{Context, Result};
use comfy_table::{presets::UTF8_FULL_CONDENSED, Table};
use indicatif::{ProgressBar, ProgressStyle};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// A bar over `len` `unit`s with the elapsed time and a message (hidden when stderr is not
/// a terminal: long jobs also print a line per finished item).
pub fn bar(len: u64, unit: &str) -> ProgressBar {
    ProgressBar::new(len).with_style(
        ProgressStyle::with_template(&format!(
            "{{spinner}} [{{elapsed_precise}}] {{bar:30}} {{pos}}/{{len}} {unit}  {{msg}}  (eta {{eta}})"
        ))
        .expect("a valid template"),
    )
}

/// A line above the bar, or on stderr where the bar is hidden (a job's log file), so that a
/// long job's log shows how far it is.
pub fn note(bar: &ProgressBar, line: String) {
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

/// The summary-table style of every command.
pub fn table(header: impl Into<comfy_table::Row>) -> Table {
    let mut t = Table::new();
    t.load_preset(UTF8_FULL_CONDENSED).set_header(header);
    t
}

/// Sets the returned flag on Ctrl-C or SIGTERM (`timeout`, `docker stop`, batch schedulers):
/// the loop finishes its item, saves and exits with [`crate::args::EXIT_INTERRUPTED`].
pub fn on_interrupt() -> Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    let set = flag.clone();
    ctrlc::set_handler(move || set.store(true, Ordering::SeqCst))
        .context("installing the Ctrl-C handler")?;
    Ok(flag)
}

/// One finished (or interrupted) episode.
#[derive(Clone, Debug)]
pub struct EpisodeRow {
    pub seed: u64,
    pub steps: u32,
    pub success: bool,
    pub note: String,
}

pub fn episodes_table(rows: &[EpisodeRow], wall: Duration) -> String {
    let mut per = Table::new();
    per.load_preset(UTF8_FULL_CONDENSED)
        .set_header(["seed", "steps", "outcome"]);
    for r in rows {
        per.add_row([r.seed.to_string(), r.steps.to_string(), r.note.clone()]);
    }
    let steps: u32 = rows.iter().map(|r| r.steps).sum();
    let successes = rows.iter().filter(|r| r.success).count();
    let secs = wall.as_secs_f64();
    let mut total = Table::new();
    total
        .load_preset(UTF8_FULL_CONDENSED)
        .set_header(["episodes", "successes", "steps", "wall time", "steps/s"])
        .add_row([
            rows.len().to_string(),
            format!("{successes}/{}", rows.len()),
            steps.to_string(),
            format!("{secs:.1} s"),
            format!("{:.2}", if secs > 0.0 { steps as f64 / secs } else { 0.0 }),
        ]);
    format!("{per}\n{total}")
}

/// Runs `f` with this process's stderr (fd 2) caught in a temporary file, then writes back
/// the lines `keep` accepts: for a library that prints what users need not see. Without a
/// temporary file it runs `f` unfiltered.
pub fn filter_stderr<T>(f: impl FnOnce() -> T, keep: impl Fn(&str) -> bool) -> T {
    use std::io::{Read, Seek, Write};
    use std::os::fd::AsRawFd;
    let Ok(mut tmp) = tempfile_in_tmp() else {
        return f();
    };
    let _ = std::io::stderr().flush();
    // SAFETY: plain fd syscalls; fd 2 is restored before returning.
    let saved = unsafe { libc::dup(2) };
    if saved < 0 || unsafe { libc::dup2(tmp.as_raw_fd(), 2) } < 0 {
        return f();
    }
    let out = f();
    let _ = std::io::stderr().flush();
    unsafe {
        libc::dup2(saved, 2);
        libc::close(saved);
    }
    let mut text = String::new();
    if tmp.rewind().is_ok() && tmp.read_to_string(&mut text).is_ok() {
        let kept: String = text
            .lines()
            .filter(|l| keep(l))
            .map(|l| format!("{l}\n"))
            .collect();
        let _ = std::io::stderr().write_all(kept.as_bytes());
    }
    out
}

/// An unnamed file in the temporary folder (removed when closed).
fn tempfile_in_tmp() -> std::io::Result<std::fs::File> {
    let path = std::env::temp_dir().join(format!(".slotscope-stderr-{}", std::process::id()));
    let f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(true)
        .open(&path)?;
    std::fs::remove_file(&path)?;
    Ok(f)
}
