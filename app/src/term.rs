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
