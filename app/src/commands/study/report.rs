//! The study's results: one row per arm from its eval report, `report.md` / `report.json`.

use super::plan::{Arm, Plan};
use super::ArmDirs;
use anyhow::{Context, Result};
use serde::{Deserialize, Deserializer, Serialize};
use slotscope_core::evaluation::FIRST_EVAL_SEED;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The taxonomy's classes, in the report's order.
pub const CLASSES: [&str; 5] = ["Idle", "No-Grasp", "Drop", "Near-Miss", "Unknown"];

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Row {
    pub arm: String,
    pub encoder: String,
    pub goal: String,
    pub env: String,
    pub seed: u64,
    pub tokens_per_frame: usize,
    /// False while the arm's evaluation is not finished (a shard still running).
    pub done: bool,
    /// Percent per stability block, their mean and population std (`mean_std`, as eval's).
    pub success_rates: Vec<f64>,
    #[serde(deserialize_with = "nan_if_null")]
    pub mean: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub std: f64,
    pub checkpoint: Option<String>,
    /// Over the stability blocks: episodes counted, successes, failures per class.
    pub episodes: u64,
    pub successes: u64,
    pub failures: BTreeMap<String, u64>,
    /// Counted episodes that grasped the object at some step (successes included): the first
    /// skill, graded where success is 0 for every arm.
    pub grasped: u64,
    /// Median over the counted episodes of the closest TCP-to-goal approach (m).
    #[serde(deserialize_with = "nan_if_null")]
    pub closest_median_m: f64,
    /// The training loss of the last epoch (`run/loss.csv`): how well the arm's tokens fit
    /// the demos, beside how well its policy then acts.
    #[serde(deserialize_with = "nan_if_null")]
    pub final_loss: f64,
    /// Wall seconds per stage (features, train, eval) on this machine.
    pub seconds: BTreeMap<String, f64>,
    pub paper_mean: Option<f64>,
    pub paper_std: Option<f64>,
}

/// A scored arm for the study's unit tests: 60 episodes, none succeeding, no failure counted;
/// tests override the fields they are about.
#[cfg(test)]
impl Row {
    pub fn example(arm: &str) -> Row {
        Row {
            arm: arm.into(),
            encoder: "spot-small".into(),
            goal: "2d-approx".into(),
            env: "PickCube-v1".into(),
            seed: 0,
            tokens_per_frame: 14,
            done: true,
            success_rates: vec![0.0; 3],
            mean: 0.0,
            std: 0.0,
            checkpoint: None,
            episodes: 60,
            successes: 0,
            failures: CLASSES.iter().map(|c| (c.to_string(), 0)).collect(),
            grasped: 0,
            closest_median_m: 0.05,
            final_loss: 0.08,
            seconds: Default::default(),
            paper_mean: None,
            paper_std: None,
        }
    }
}

/// JSON writes NaN (an arm not yet scored) as null: read it back as NaN.
fn nan_if_null<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// Whether an eval folder holds its finished report with `blocks` stability blocks. An
/// interrupted eval (a stopped study, a session's end) writes its report too, with the seeds
/// it did not reach counted in `missing_seeds`: that one is not done, and resumes.
pub fn eval_done(dir: &Path, blocks: u64) -> bool {
    read_json(&dir.join("report.json")).is_some_and(|r| {
        r["missing_seeds"].as_u64() == Some(0)
            && r["stability"]["success_rates"]
                .as_array()
                .is_some_and(|a| a.len() as u64 == blocks)
    })
}

fn read_json(path: &Path) -> Option<serde_json::Value> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

pub fn add_seconds(logs: &Path, stage: &str, s: f64) -> Result<()> {
    let path = logs.join("seconds.json");
    let mut m: BTreeMap<String, f64> = read_json(&path)
        .and_then(|v| serde_json::from_value(v).ok())
        .unwrap_or_default();
    *m.entry(stage.to_owned()).or_default() += s;
    crate::files::write_bytes(&path, serde_json::to_string_pretty(&m)?)
}

pub fn collect(plan: &Plan, out: &Path) -> Result<Vec<Row>> {
    plan.arms.iter().map(|a| row(plan, a, out)).collect()
}

/// `--merge FROM`: the rows of `from`, a report.json this plan wrote in another checkout
/// (checked before the study writes anything).
pub fn read_other(plan: &Plan, path: &Path, from: &Path) -> Result<Vec<Row>> {
    let bad = || {
        format!(
            "--merge {}: not a study's report.json (one `slotscope study PLAN --report` wrote)",
            from.display()
        )
    };
    let r = read_json(from).with_context(bad)?;
    let theirs: Plan = serde_json::from_value(r["plan"].clone()).with_context(bad)?;
    plan.check_mergeable(path, &theirs, from)?;
    serde_json::from_value(r["arms"].clone()).with_context(bad)
}

/// Each arm of `rows` not finished here is taken from `theirs` (read from `from`) where it is
/// finished there. Returns the arms taken.
pub fn take_finished(rows: &mut [Row], theirs: &[Row], from: &Path) -> Vec<(String, PathBuf)> {
    let mut taken = Vec::new();
    for row in rows.iter_mut().filter(|r| !r.done) {
        if let Some(t) = theirs.iter().find(|t| t.arm == row.arm && t.done) {
            // The paper's number from this binary's table, as for the arms run here.
            *row = Row {
                paper_mean: row.paper_mean,
                paper_std: row.paper_std,
                ..t.clone()
            };
            // A class the other file does not name counted none there.
            for c in CLASSES {
                row.failures.entry(c.to_owned()).or_insert(0);
            }
            taken.push((row.arm.clone(), from.to_path_buf()));
        }
    }
    taken
}

fn row(plan: &Plan, arm: &Arm, out: &Path) -> Result<Row> {
    let d = ArmDirs::of(arm, out);
    let paper = arm.paper();
    let mut row = Row {
        arm: arm.name.clone(),
        encoder: arm.encoder.clone(),
        goal: arm.goal.clone(),
        env: arm.env.clone(),
        seed: arm.seed,
        tokens_per_frame: arm.kind()?.tokens_per_frame(),
        done: eval_done(&d.eval, plan.budget.blocks),
        success_rates: Vec::new(),
        mean: f64::NAN,
        std: f64::NAN,
        checkpoint: None,
        episodes: 0,
        successes: 0,
        failures: CLASSES.iter().map(|c| (c.to_string(), 0)).collect(),
        grasped: 0,
        closest_median_m: f64::NAN,
        final_loss: last_loss(&d.run.join("loss.csv")),
        seconds: read_json(&d.logs.join("seconds.json"))
            .and_then(|v| serde_json::from_value(v).ok())
            .unwrap_or_default(),
        paper_mean: paper.map(|p| p.0),
        paper_std: paper.and_then(|p| p.1),
    };
    // Scored runs of another study: their features and training were timed there.
    if let Some(dir) = &plan.trained_in {
        let theirs: BTreeMap<String, f64> =
            read_json(&dir.join("arms").join(&arm.name).join("logs/seconds.json"))
                .and_then(|v| serde_json::from_value(v).ok())
                .unwrap_or_default();
        for stage in ["features", "train"] {
            if let Some(&t) = theirs.get(stage) {
                row.seconds.entry(stage.into()).or_insert(t);
            }
        }
    }
    if !row.done {
        return Ok(row);
    }
    let r = read_json(&d.eval.join("report.json"))
        .with_context(|| format!("cannot read {}", d.eval.join("report.json").display()))?;
    let st = &r["stability"];
    row.success_rates = st["success_rates"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_f64())
                .map(|v| 100.0 * v)
                .collect()
        })
        .unwrap_or_default();
    row.mean = 100.0 * st["mean"].as_f64().unwrap_or(f64::NAN);
    row.std = 100.0 * st["std"].as_f64().unwrap_or(f64::NAN);
    row.checkpoint = st["checkpoint"].as_str().map(|c| {
        Path::new(c)
            .file_name()
            .map_or(c.to_owned(), |n| n.to_string_lossy().into_owned())
    });
    let mut closest = Vec::new();
    for b in r["blocks"].as_array().into_iter().flatten() {
        if !b["name"].as_str().is_some_and(|n| n.starts_with("run ")) {
            continue; // the sweep block chose the checkpoint; it is not reported
        }
        for e in b["episodes"].as_array().into_iter().flatten() {
            if e["trivial"].as_bool() == Some(true) {
                continue;
            }
            row.grasped += u64::from(!e["first_grasp_step"].is_null());
            closest.extend(e["min_tcp_to_goal"].as_f64());
        }
        let s = &b["summary"];
        row.episodes += s["counted"].as_u64().unwrap_or(0);
        row.successes += s["successes"].as_u64().unwrap_or(0);
        for f in s["failures"].as_array().into_iter().flatten() {
            if let (Some(label), Some(n)) = (f[0].as_str(), f[1].as_u64()) {
                *row.failures.entry(label.to_owned()).or_default() += n;
            }
        }
    }
    row.closest_median_m = slotscope_core::evaluation::median(closest);
    Ok(row)
}

/// The `loss` of the last row of a `loss.csv` (`epoch,loss`); NaN when there is none.
fn last_loss(path: &Path) -> f64 {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| {
            t.lines()
                .skip(1)
                .filter_map(|l| l.split(',').nth(1)?.trim().parse().ok())
                .last()
        })
        .unwrap_or(f64::NAN)
}

pub fn pct(mean: f64, std: Option<f64>) -> String {
    match std {
        _ if mean.is_nan() => "—".into(),
        Some(s) if !s.is_nan() => format!("{mean:.1} ± {s:.1}"),
        _ => format!("{mean:.1}"),
    }
}

pub fn minutes(row: &Row, stage: &str) -> String {
    row.seconds
        .get(stage)
        .map_or("—".into(), |s| format!("{:.1}", s / 60.0))
}

pub fn table(rows: &[Row]) -> comfy_table::Table {
    let mut t = crate::term::table([
        "arm",
        "encoder",
        "goal",
        "env",
        "tokens/frame",
        "success %",
        "paper %",
        "No-Grasp",
        "Drop",
        "Near-Miss",
        "Idle",
        "Unknown",
        "grasped",
        "closest cm",
        "train loss",
        "train min",
        "eval min",
    ]);
    for r in rows {
        t.add_row(cells(r));
    }
    t
}

fn cells(r: &Row) -> Vec<String> {
    vec![
        r.arm.clone(),
        r.encoder.clone(),
        r.goal.clone(),
        r.env.clone(),
        r.tokens_per_frame.to_string(),
        if r.done {
            pct(r.mean, Some(r.std))
        } else {
            "pending".into()
        },
        r.paper_mean.map_or("—".into(), |m| pct(m, r.paper_std)),
        r.failures["No-Grasp"].to_string(),
        r.failures["Drop"].to_string(),
        r.failures["Near-Miss"].to_string(),
        r.failures["Idle"].to_string(),
        r.failures["Unknown"].to_string(),
        if r.done {
            format!("{} / {}", r.grasped, r.episodes)
        } else {
            "—".into()
        },
        if r.closest_median_m.is_nan() {
            "—".into()
        } else {
            format!("{:.1}", 100.0 * r.closest_median_m)
        },
        if r.final_loss.is_nan() {
            "—".into()
        } else {
            format!("{:.3}", r.final_loss)
        },
        minutes(r, "train"),
        minutes(r, "eval"),
    ]
}

/// `merged`: the arms `--merge` took from another report.json, named under the table.
pub fn write(plan: &Plan, rows: &[Row], merged: &[(String, PathBuf)], out: &Path) -> Result<()> {
    let b = &plan.budget;
    let mut md = String::new();
    let _ = writeln!(md, "# slotscope study: {}\n", plan.name);
    let _ = writeln!(
        md,
        "Budget (every arm): the first {} demos, `train --config {} --epochs {} --save-every {} \
         --batch-size {} --lr {} --normalize-tokens {}`; the checkpoint sweep on seeds 10000–{} \
         (chooses the checkpoint, not reported), then {} blocks × {} held-out episodes on the \
         seeds after it, {} steps at most. Success is mean ± std over the blocks (percent); \
         the taxonomy counts are summed over the blocks; `grasped` counts the reported episodes \
         that grasped at some step, `closest cm` is their median closest TCP-to-goal approach; `train loss` is the \
         last epoch's.\n",
        b.demos,
        b.preset,
        b.epochs,
        b.save_every,
        b.batch_size,
        b.lr,
        b.normalize_tokens,
        FIRST_EVAL_SEED + b.sweep_episodes - 1,
        b.blocks,
        b.block_episodes,
        b.max_steps
    );
    // The pixel arms' backbone: the plan's `weights`, else the bundled spot-small.
    if plan.arms.iter().any(|a| a.encoder != "state") {
        let w = plan
            .weights
            .clone()
            .unwrap_or_else(crate::assets::encoder_weights);
        let _ = writeln!(
            md,
            "Pixel arms' encoder weights: `{}`.\n",
            crate::assets::shown(&w)
        );
    }
    let _ = writeln!(
        md,
        "| arm | encoder | goal | env | tokens/frame | success % | paper % | No-Grasp | Drop | Near-Miss | Idle | Unknown | grasped | closest cm | train loss | train min | eval min |"
    );
    let _ = writeln!(md, "|{}", "---|".repeat(17));
    for r in rows {
        let _ = writeln!(md, "| {} |", cells(r).join(" | "));
    }
    let _ = writeln!(
        md,
        "\nPer block (percent): {}\n\n![success](success.png)\n\n![taxonomy](taxonomy.png)",
        rows.iter()
            .map(|r| format!(
                "{} {:?}",
                r.arm,
                r.success_rates
                    .iter()
                    .map(|v| format!("{v:.1}"))
                    .collect::<Vec<_>>()
            ))
            .collect::<Vec<_>>()
            .join("; ")
    );
    if !merged.is_empty() {
        let _ = writeln!(
            md,
            "\nArms scored in another checkout (`--merge`): {}.",
            merged
                .iter()
                .map(|(a, f)| format!("{a} from `{}`", crate::assets::shown(f)))
                .collect::<Vec<_>>()
                .join("; ")
        );
    }
    let merged: BTreeMap<&str, String> = merged
        .iter()
        .map(|(a, f)| (a.as_str(), crate::assets::shown(f)))
        .collect();
    crate::files::write_bytes(&out.join("report.md"), md)?;
    crate::files::write_bytes(
        &out.join("report.json"),
        serde_json::to_string_pretty(&serde_json::json!({
            "plan": plan,
            "arms": rows,
            "merged": merged,
        }))?,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn done_with(report: serde_json::Value) -> bool {
        let d = std::env::temp_dir().join(format!("slotscope-eval-done-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("report.json"), report.to_string()).unwrap();
        let done = eval_done(&d, 3);
        std::fs::remove_dir_all(&d).unwrap();
        done
    }

    #[test]
    fn an_interrupted_eval_is_not_done() {
        let rates = serde_json::json!({"success_rates": [0.11, 0.147, 0.0]});
        assert!(done_with(
            serde_json::json!({"stability": rates, "missing_seeds": 0})
        ));
        // What a study stopped in block 2 left: three blocks named, 125 seeds not run.
        assert!(!done_with(
            serde_json::json!({"stability": rates, "missing_seeds": 125})
        ));
        assert!(!done_with(serde_json::json!({"stability": rates})));
        assert!(!done_with(serde_json::json!({
            "stability": {"success_rates": [0.1, 0.2]}, "missing_seeds": 0
        })));
        assert!(!eval_done(Path::new("/nonexistent/eval"), 3));
    }
}
