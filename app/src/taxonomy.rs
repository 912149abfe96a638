//! `slotscope taxonomy`: classify recorded episode traces, and the shared loading of the
//! thresholds.
//!
//! The JSON-lines schema: one object per line, one episode per object, per-step arrays of
//! equal length (step t = the action taken at t and what it led to):
//!
//! ```text
//! {"seed": 10000, "actions": [[q1..q7, gripper], ...], "is_grasped": [false, ...],
//!  "tcp_to_goal": [0.21, ...], "success": [false, ...]}
//! ```
//!
//! `slotscope record --traces FILE.jsonl` writes exactly this.

use crate::cli::TaxonomyArgs;
use anyhow::{Context, Result};
use comfy_table::{presets::UTF8_FULL_CONDENSED, Table};
use slotscope_core::taxonomy::{classify, Classification, EpisodeTrace, Label, Thresholds};
use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::{Path, PathBuf};

/// `assets/config/taxonomy.toml` of the checkout this binary runs from (see `checkout`).
pub fn default_config() -> PathBuf {
    crate::checkout::path("assets/config/taxonomy.toml")
}

pub fn load_thresholds(path: &Path) -> Result<Thresholds> {
    let text = std::fs::read_to_string(path).with_context(|| {
        format!(
            "cannot read the taxonomy config {} (see assets/config/taxonomy.toml)",
            path.display()
        )
    })?;
    toml::from_str(&text).with_context(|| format!("bad taxonomy config {}", path.display()))
}

pub fn read_traces(path: &Path) -> Result<Vec<EpisodeTrace>> {
    let f = std::fs::File::open(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
        let line = line?;
        if line.trim().is_empty() {
            continue;
        }
        let t: EpisodeTrace = serde_json::from_str(&line).with_context(|| {
            format!("{}:{}: not an episode trace (keys seed, actions, is_grasped, tcp_to_goal, success)", path.display(), i + 1)
        })?;
        out.push(t);
    }
    Ok(out)
}

/// One line on why an episode ended as it did, for logs and tables.
pub fn describe(c: &Classification) -> String {
    let at = c
        .deciding_step
        .map(|s| format!(" at step {s}"))
        .unwrap_or_default();
    match c.label {
        Label::Success => format!("Success{at}"),
        Label::Idle => format!("Idle (mean action variance {:.2e})", c.mean_action_variance),
        Label::NoGrasp => format!("No-Grasp (closest approach {:.3} m{at})", c.min_tcp_to_goal),
        Label::Drop => format!(
            "Drop{at} (grasped at step {})",
            c.first_grasp_step.unwrap_or(0)
        ),
        Label::NearMiss => format!(
            "Near-Miss (closest approach {:.3} m{at})",
            c.min_tcp_to_goal
        ),
        Label::Unknown => format!("Unknown (closest approach {:.3} m{at})", c.min_tcp_to_goal),
    }
}

pub fn class_table(rows: &[(u64, Classification)]) -> String {
    let mut counts: BTreeMap<Label, usize> = BTreeMap::new();
    for (_, c) in rows {
        *counts.entry(c.label).or_default() += 1;
    }
    let failed = rows
        .iter()
        .filter(|(_, c)| c.label != Label::Success)
        .count();
    let mut t = Table::new();
    t.load_preset(UTF8_FULL_CONDENSED).set_header([
        "class",
        "episodes",
        "share of all",
        "share of failures",
    ]);
    for label in Label::ALL {
        let n = counts.get(&label).copied().unwrap_or(0);
        let of_failed = if label == Label::Success || failed == 0 {
            "—".into()
        } else {
            format!("{:.1}%", 100.0 * n as f64 / failed as f64)
        };
        t.add_row([
            label.name().to_owned(),
            n.to_string(),
            format!("{:.1}%", 100.0 * n as f64 / rows.len().max(1) as f64),
            of_failed,
        ]);
    }
    t.to_string()
}

pub fn run(args: &TaxonomyArgs) -> Result<()> {
    let thresholds = load_thresholds(args.config.as_deref().unwrap_or(&default_config()))?;
    let traces = read_traces(&args.traces)?;
    let mut rows = Vec::with_capacity(traces.len());
    let mut per = Table::new();
    per.load_preset(UTF8_FULL_CONDENSED)
        .set_header(["seed", "steps", "label", "evidence"]);
    for t in &traces {
        let c = classify(t, &thresholds)?;
        per.add_row([
            t.seed.to_string(),
            t.actions.len().to_string(),
            c.label.to_string(),
            describe(&c),
        ]);
        rows.push((t.seed, c));
    }
    println!("{per}");
    println!("{}", class_table(&rows));
    Ok(())
}
