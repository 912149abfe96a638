//! `study JOIN.toml --join`: one report over arms of several studies, read from the
//! `report.json`s they wrote (committed under docs/study/<plan>/), so that a clean checkout
//! rebuilds the combined report without the studies' data. Arms of one configuration
//! (encoder, goal, env, budget) with different training seeds are pooled: the spread between
//! seeds is the yardstick for the spread between arms.

use super::figures;
use super::plan::Arm;
use super::report::{self, Row};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use slotscope_core::evaluation::{mean_sample_std, FIRST_EVAL_SEED};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The join file: a title, an intro, and sections of picked arms.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Join {
    title: String,
    #[serde(default)]
    intro: String,
    section: Vec<Section>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Section {
    /// Names the section's figures (`<id>-success.png`); letters, digits and `-` only.
    id: String,
    title: String,
    /// Text under the tables: what the section does not hold, and why.
    #[serde(default)]
    note: String,
    arm: Vec<Pick>,
}

/// One arm of one study: its `report.json` and the arm's name there.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Pick {
    report: PathBuf,
    arm: String,
    /// The short name in the tables and figures (default: the arm's name).
    label: Option<String>,
}

/// A picked arm: its row, where it came from, and the budget it was trained and scored under.
#[derive(Debug, Serialize)]
struct Picked {
    label: String,
    report: String,
    budget: String,
    row: Row,
}

/// Configurations over training seeds: one line per (encoder, goal, env, budget).
#[derive(Debug, Serialize, PartialEq)]
pub struct Pooled {
    pub encoder: String,
    pub goal: String,
    pub env: String,
    pub budget: String,
    pub seeds: Vec<u64>,
    /// Each seed's mean over its blocks (percent), in `seeds`' order.
    pub seed_means: Vec<f64>,
    /// The mean of the seeds' means and their sample std (NaN for one seed).
    pub mean: f64,
    pub std_over_seeds: f64,
    pub episodes: u64,
    pub successes: u64,
    pub grasped: u64,
}

pub fn run(file: &Path, out: Option<&Path>) -> Result<()> {
    let file = &crate::assets::resolve(&file.to_string_lossy());
    let text = std::fs::read_to_string(file)
        .with_context(|| format!("cannot read the join file {}", file.display()))?;
    let join: Join = toml::from_str(&text).with_context(|| {
        format!(
            "{} is not a join file (title, intro, [[section]] with id, title, note and [[section.arm]] report/arm/label)",
            file.display()
        )
    })?;
    let stem = file
        .file_stem()
        .context("the join file needs a file name")?
        .to_string_lossy()
        .into_owned();
    let dir = match out {
        Some(o) => o.to_owned(),
        None => file.parent().unwrap_or(Path::new(".")).to_owned(),
    };
    let fig_dir = dir.join(&stem);
    std::fs::create_dir_all(&fig_dir)
        .with_context(|| format!("cannot create {}", fig_dir.display()))?;

    let mut md = format!("# {}\n\n", join.title);
    if !join.intro.trim().is_empty() {
        let _ = writeln!(md, "{}\n", join.intro.trim());
    }
    let mut picked_all = Vec::new();
    for s in &join.section {
        if s.id.is_empty() || !s.id.chars().all(|c| c.is_ascii_alphanumeric() || c == '-') {
            bail!(
                "{}: section id {:?}: use letters, digits and `-` (it names the figures)",
                file.display(),
                s.id
            );
        }
        picked_all.push(s.arm.iter().map(pick).collect::<Result<Vec<_>>>()?);
    }
    // One budget label across the sections: B2 in (a) is B2 in (b).
    let mut budgets: Vec<String> = Vec::new();
    for p in picked_all.iter().flatten() {
        if !budgets.contains(&p.budget) {
            budgets.push(p.budget.clone());
        }
    }
    let mut sections = Vec::new();
    for (s, picked) in join.section.iter().zip(picked_all) {
        let pooled = pool(&picked);
        section_md(&mut md, s, &picked, &pooled, &budgets, &stem);
        let rows: Vec<Row> = picked
            .iter()
            .map(|p| Row {
                arm: p.label.clone(),
                ..p.row.clone()
            })
            .collect();
        figures::write(
            &s.title,
            &rows,
            &fig_dir.join(format!("{}-success.png", s.id)),
            &fig_dir.join(format!("{}-taxonomy.png", s.id)),
        )?;
        sections.push(serde_json::json!({
            "id": s.id, "title": s.title, "arms": picked, "pooled": pooled,
        }));
    }
    let md_path = dir.join(format!("{stem}.md"));
    crate::files::write_bytes(&md_path, md)?;
    crate::files::write_bytes(
        &dir.join(format!("{stem}.json")),
        serde_json::to_string_pretty(&serde_json::json!({
            "title": join.title, "sections": sections,
        }))?,
    )?;
    println!(
        "study: {} ({}.json, figures in {})",
        md_path.display(),
        stem,
        fig_dir.display()
    );
    Ok(())
}

fn pick(p: &Pick) -> Result<Picked> {
    let path = crate::assets::resolve(&p.report.to_string_lossy());
    let r: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {} (a study's report.json: run `slotscope study PLAN --report` and copy it there)", path.display()))?,
    )
    .with_context(|| format!("{} is not JSON", path.display()))?;
    let arms = r["arms"].as_array().map(Vec::as_slice).unwrap_or_default();
    let Some(a) = arms.iter().find(|a| a["arm"] == p.arm.as_str()) else {
        let names: Vec<&str> = arms.iter().filter_map(|a| a["arm"].as_str()).collect();
        bail!(
            "{} has no arm {:?} (its arms: {})",
            p.report.display(),
            p.arm,
            names.join(", ")
        );
    };
    let mut row: Row = serde_json::from_value(a.clone())
        .with_context(|| format!("{}: arm {} is not a study row", p.report.display(), p.arm))?;
    // The paper's number from this binary's table, not the one the study wrote then.
    let paper = Arm {
        name: row.arm.clone(),
        encoder: row.encoder.clone(),
        goal: row.goal.clone(),
        env: row.env.clone(),
        seed: row.seed,
        batch_size: None,
    }
    .paper();
    (row.paper_mean, row.paper_std) = (paper.map(|p| p.0), paper.and_then(|p| p.1));
    Ok(Picked {
        label: p.label.clone().unwrap_or_else(|| p.arm.clone()),
        report: p.report.display().to_string(),
        budget: budget(&r["plan"], &p.arm, &row),
        row,
    })
}

/// The arm's training budget and evaluation, in one line: what must match for two arms to be
/// compared, or pooled over seeds.
fn budget(plan: &serde_json::Value, arm: &str, row: &Row) -> String {
    let b = &plan["budget"];
    let batch = plan["arm"]
        .as_array()
        .and_then(|arms| arms.iter().find(|a| a["name"] == arm))
        .and_then(|a| a["batch_size"].as_u64())
        .or_else(|| b["batch_size"].as_u64())
        .unwrap_or(0);
    let weights = if row.encoder == "state" {
        "no pixels".to_owned()
    } else {
        match plan["weights"].as_str() {
            // Shown from `assets/`, the same on every checkout.
            Some(w) => w
                .find("assets/")
                .map_or(w, |i| &w[i..])
                .trim_end_matches("/encoder.safetensors")
                .to_owned(),
            None => "bundled weights".to_owned(),
        }
    };
    let sweep = b["sweep_episodes"].as_u64().unwrap_or(0);
    let (blocks, n) = (
        b["blocks"].as_u64().unwrap_or(0),
        b["block_episodes"].as_u64().unwrap_or(0),
    );
    format!(
        "{} demos, `{}`, {} epochs, batch {}, lr {}, tokens {}, {}; sweep 10000–{}, {} × {} on {}–{}, ≤ {} steps",
        b["demos"],
        b["preset"].as_str().unwrap_or("?"),
        b["epochs"],
        batch,
        b["lr"],
        b["normalize_tokens"].as_str().unwrap_or("?"),
        weights,
        FIRST_EVAL_SEED + sweep.max(1) - 1,
        blocks,
        n,
        FIRST_EVAL_SEED + sweep,
        FIRST_EVAL_SEED + sweep + blocks * n - 1,
        b["max_steps"],
    )
}

/// Pools the finished arms of each (encoder, goal, env, budget) over their training seeds, in
/// the order the configurations first appear.
fn pool(picked: &[Picked]) -> Vec<Pooled> {
    let mut out: Vec<Pooled> = Vec::new();
    for p in picked.iter().filter(|p| p.row.done) {
        let r = &p.row;
        let i = match out.iter().position(|c| {
            (
                c.encoder.as_str(),
                c.goal.as_str(),
                c.env.as_str(),
                c.budget.as_str(),
            ) == (
                r.encoder.as_str(),
                r.goal.as_str(),
                r.env.as_str(),
                p.budget.as_str(),
            )
        }) {
            Some(i) => i,
            None => {
                out.push(Pooled {
                    encoder: r.encoder.clone(),
                    goal: r.goal.clone(),
                    env: r.env.clone(),
                    budget: p.budget.clone(),
                    seeds: Vec::new(),
                    seed_means: Vec::new(),
                    mean: f64::NAN,
                    std_over_seeds: f64::NAN,
                    episodes: 0,
                    successes: 0,
                    grasped: 0,
                });
                out.len() - 1
            }
        };
        let c = &mut out[i];
        c.seeds.push(r.seed);
        c.seed_means.push(r.mean);
        c.episodes += r.episodes;
        c.successes += r.successes;
        c.grasped += r.grasped;
    }
    for c in &mut out {
        (c.mean, c.std_over_seeds) = mean_sample_std(&c.seed_means);
    }
    out
}

/// One section's table, its budgets (labelled by their place in `budgets`, the join's), the
/// table over seeds, its note and the links to its figures.
fn section_md(
    md: &mut String,
    s: &Section,
    picked: &[Picked],
    pooled: &[Pooled],
    budgets: &[String],
    stem: &str,
) {
    let letter = |b: &str| {
        let i = budgets.iter().position(|x| *x == b).unwrap_or(0);
        format!("B{}", i + 1)
    };
    let _ = writeln!(md, "## {}\n", s.title);
    let _ = writeln!(
        md,
        "| arm | encoder | goal | env | seed | tokens/frame | budget | episodes | success % | per block | paper % | No-Grasp | Drop | Near-Miss | Idle | Unknown | grasped | closest cm | train loss | train min | eval min | from |"
    );
    let _ = writeln!(md, "|{}", "---|".repeat(22));
    for p in picked {
        let r = &p.row;
        let done = |v: String| if r.done { v } else { "pending".into() };
        let count = |c: &str| {
            if r.done {
                r.failures[c].to_string()
            } else {
                "—".into()
            }
        };
        let num = |v: f64, f: &dyn Fn(f64) -> String| if v.is_nan() { "—".into() } else { f(v) };
        let cells = [
            p.label.clone(),
            r.encoder.clone(),
            r.goal.clone(),
            r.env.clone(),
            r.seed.to_string(),
            r.tokens_per_frame.to_string(),
            letter(&p.budget),
            r.episodes.to_string(),
            done(report::pct(r.mean, Some(r.std))),
            r.success_rates
                .iter()
                .map(|v| format!("{v:.0}"))
                .collect::<Vec<_>>()
                .join(", "),
            r.paper_mean
                .map_or("—".into(), |m| report::pct(m, r.paper_std)),
            count("No-Grasp"),
            count("Drop"),
            count("Near-Miss"),
            count("Idle"),
            count("Unknown"),
            done(format!("{}/{}", r.grasped, r.episodes)),
            num(r.closest_median_m, &|m| format!("{:.1}", 100.0 * m)),
            num(r.final_loss, &|l| format!("{l:.3}")),
            report::minutes(r, "train"),
            report::minutes(r, "eval"),
            format!("`{}`", p.report.trim_end_matches("/report.json")),
        ];
        let _ = writeln!(md, "| {} |", cells.join(" | "));
    }
    let _ = writeln!(md);
    for (i, b) in budgets.iter().enumerate() {
        if picked.iter().any(|p| p.budget == *b) {
            let _ = writeln!(md, "- B{}: {b}", i + 1);
        }
    }
    let _ = writeln!(
        md,
        "\nOver training seeds (one line per encoder, goal, env and budget; the mean of the seeds' means, the sample std between seeds, n − 1):\n"
    );
    let _ = writeln!(
        md,
        "| encoder | goal | env | budget | seeds | success % per seed | mean ± std over seeds | successes | grasped |"
    );
    let _ = writeln!(md, "|{}", "---|".repeat(9));
    for c in pooled {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} | {}/{} | {}/{} |",
            c.encoder,
            c.goal,
            c.env,
            letter(&c.budget),
            c.seeds
                .iter()
                .map(u64::to_string)
                .collect::<Vec<_>>()
                .join(", "),
            c.seed_means
                .iter()
                .map(|m| format!("{m:.1}"))
                .collect::<Vec<_>>()
                .join(", "),
            if c.std_over_seeds.is_nan() {
                format!("{:.1} (one seed)", c.mean)
            } else {
                format!("{:.1} ± {:.1}", c.mean, c.std_over_seeds)
            },
            c.successes,
            c.episodes,
            c.grasped,
            c.episodes
        );
    }
    if !s.note.trim().is_empty() {
        let _ = writeln!(md, "\n{}", s.note.trim());
    }
    let _ = writeln!(
        md,
        "\n![{} success]({stem}/{}-success.png)\n\n![{} taxonomy]({stem}/{}-taxonomy.png)\n",
        s.id, s.id, s.id, s.id
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    fn picked(encoder: &str, seed: u64, mean: f64, successes: u64, budget: &str) -> Picked {
        Picked {
            label: format!("{encoder}-{seed}"),
            report: "r".into(),
            budget: budget.into(),
            row: Row {
                encoder: encoder.into(),
                seed,
                success_rates: vec![mean; 3],
                mean,
                successes,
                grasped: successes + 1,
                ..Row::example(&format!("{encoder}-{seed}"))
            },
        }
    }

    /// A budget's label is its place among all the join's budgets, so the same budget reads
    /// the same in every section, and a section lists only the budgets its rows use.
    #[test]
    fn a_budget_keeps_its_label_across_sections() {
        let budgets = ["first".to_string(), "second".to_string()];
        let s = Section {
            id: "b".into(),
            title: "t".into(),
            note: String::new(),
            arm: Vec::new(),
        };
        let rows = [picked("spot-small", 0, 11.7, 7, "second")];
        let mut md = String::new();
        section_md(&mut md, &s, &rows, &pool(&rows), &budgets, "report");
        assert!(md.contains("- B2: second"), "{md}");
        assert!(md.contains("| B2 |"), "{md}");
        assert!(!md.contains("B1"), "{md}");
    }

    #[test]
    fn seeds_of_one_configuration_pool_and_other_budgets_stay_apart() {
        let rows = [
            picked("spot-small", 0, 11.7, 7, "B"),
            picked("global", 0, 0.0, 0, "B"),
            picked("spot-small", 1, 5.0, 3, "B"),
            picked("spot-small", 0, 13.7, 41, "other eval"),
        ];
        let p = pool(&rows);
        assert_eq!(p.len(), 3);
        assert_eq!(
            (p[0].encoder.as_str(), p[0].seeds.clone()),
            ("spot-small", vec![0, 1])
        );
        assert!((p[0].mean - 8.35).abs() < 1e-12);
        // Sample std of {11.7, 5.0}: |a - b| / √2.
        assert!((p[0].std_over_seeds - 6.7 / 2f64.sqrt()).abs() < 1e-12);
        assert_eq!((p[0].successes, p[0].episodes, p[0].grasped), (10, 120, 12));
        assert!(p[1].std_over_seeds.is_nan());
        assert_eq!((p[2].budget.as_str(), p[2].successes), ("other eval", 41));
    }
}
