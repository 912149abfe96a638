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

use anyhow::{Context, Result};
use clap::Args;
use slotscope_core::taxonomy::{classify, Classification, EpisodeTrace, Label};
use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub struct TaxonomyArgs {
    /// Episode traces, one JSON object per line (`record --traces` writes them).
    pub traces: PathBuf,
    /// Thresholds (default: assets/config/taxonomy.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
}

pub fn read_traces(path: &Path) -> Result<Vec<EpisodeTrace>> {
    if path.is_dir() {
        anyhow::bail!(
            "{} is a folder: give the episode-trace file (JSON lines, `record --traces FILE`)",
            path.display()
        );
    }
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

pub fn class_table(rows: &[(u64, Classification)]) -> String {
    let mut counts: BTreeMap<Label, usize> = BTreeMap::new();
    for (_, c) in rows {
        *counts.entry(c.label).or_default() += 1;
    }
    let failed = rows
        .iter()
        .filter(|(_, c)| c.label != Label::Success)
        .count();
    let mut t = crate::term::table(["class", "episodes", "share of all", "share of failures"]);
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
    let thresholds = crate::session::thresholds(args.config.as_deref())?;
    let traces = read_traces(&args.traces)?;
    let mut rows = Vec::with_capacity(traces.len());
    let mut per = crate::term::table(["seed", "steps", "label", "evidence"]);
    for t in &traces {
        let c = classify(t, &thresholds)?;
        per.add_row([
            t.seed.to_string(),
            t.actions.len().to_string(),
            c.label.to_string(),
            c.describe(),
        ]);
        rows.push((t.seed, c));
    }
    println!("{per}");
    println!("{}", class_table(&rows));
    Ok(())
}
