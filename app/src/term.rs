//! The table printed at the end of long work.

use comfy_table::{presets::UTF8_FULL_CONDENSED, Table};
use std::time::Duration;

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
