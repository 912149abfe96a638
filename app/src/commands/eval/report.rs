//! The evaluation report: `report.json` (everything, per episode) and `report.md` (the
//! tables a paper needs), and the merge of shard reports.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use slotscope_core::evaluation::{best, mean_std, BlockSummary, EpisodeResult, TRIVIAL_STEPS};
use slotscope_core::policy::GoalMode;
use slotscope_core::taxonomy::Thresholds;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// One line of `episodes.jsonl`.
#[derive(serde::Serialize, serde::Deserialize)]
pub struct EpisodeLine {
    pub block: String,
    pub checkpoint: PathBuf,
    #[serde(flatten)]
    pub result: EpisodeResult,
    /// The run id in the episode's recording (failures only): a resumed run keeps that
    /// recording and no other of the episode (an earlier try killed before its line).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run: Option<String>,
}

/// Everything that must be equal for two shard reports to be merged.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Settings {
    pub env: String,
    pub encoder: String,
    pub weights: PathBuf,
    pub goal: GoalMode,
    pub resolution: u32,
    pub max_steps: u32,
    pub replan_every: usize,
    pub calibration: PathBuf,
    pub thresholds: Thresholds,
}

/// One checkpoint on one block of held-out seeds: the sweep (`sweep`) or a stability run (`run k`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Block {
    pub name: String,
    pub checkpoint: PathBuf,
    /// The whole block's seeds (a shard runs a part of them).
    pub seeds: Vec<u64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BlockReport {
    #[serde(flatten)]
    pub block: Block,
    pub episodes: Vec<EpisodeResult>,
    pub summary: BlockSummary,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Stability {
    pub checkpoint: PathBuf,
    pub success_rates: Vec<f64>,
    pub mean: f64,
    pub std: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub slotscope: String,
    pub settings: Settings,
    /// `I/N` for a shard's report; `None` once complete.
    pub shard: Option<String>,
    pub blocks: Vec<BlockReport>,
    /// The sweep's best checkpoint (highest success rate, later on ties).
    pub best_checkpoint: Option<PathBuf>,
    pub stability: Option<Stability>,
    /// Seeds of the blocks with no episode in this report (a shard's, or an interrupted run's).
    pub missing_seeds: usize,
}

impl Report {
    /// Summaries, the best sweep checkpoint and the stability statistics from the episodes.
    pub fn new(settings: Settings, shard: Option<String>, mut blocks: Vec<BlockReport>) -> Report {
        for b in &mut blocks {
            b.episodes.sort_by_key(|e| e.seed);
            b.summary = BlockSummary::of(&b.episodes);
        }
        let sweep: Vec<&BlockReport> = blocks.iter().filter(|b| b.block.name == "sweep").collect();
        let best_checkpoint = best(
            &sweep
                .iter()
                .map(|b| b.summary.success_rate)
                .collect::<Vec<_>>(),
        )
        .map(|i| sweep[i].block.checkpoint.clone());
        // A run block with no counted episode (an interrupted eval's last, not begun, or one
        // of trivial successes only) has no rate: 0/0 is not 0 %.
        let runs: Vec<&BlockReport> = blocks
            .iter()
            .filter(|b| b.block.name.starts_with("run ") && b.summary.counted > 0)
            .collect();
        let stability = runs.first().map(|first| {
            let rates: Vec<f64> = runs.iter().map(|b| b.summary.success_rate).collect();
            let (mean, std) = mean_std(&rates);
            Stability {
                checkpoint: first.block.checkpoint.clone(),
                success_rates: rates,
                mean,
                std,
            }
        });
        let missing_seeds = blocks
            .iter()
            .map(|b| b.block.seeds.len().saturating_sub(b.episodes.len()))
            .sum();
        Report {
            slotscope: env!("CARGO_PKG_VERSION").into(),
            settings,
            shard,
            blocks,
            best_checkpoint,
            stability,
            missing_seeds,
        }
    }

    pub fn read(dir: &Path) -> Result<Report> {
        let p = dir.join("report.json");
        let text = std::fs::read_to_string(&p).with_context(|| {
            format!(
                "cannot read {} (an `eval --out` folder holds one)",
                p.display()
            )
        })?;
        serde_json::from_str(&text).with_context(|| format!("bad {}", p.display()))
    }

    pub fn write(&self, dir: &Path) -> Result<()> {
        crate::files::write_bytes(
            &dir.join("report.json"),
            serde_json::to_string_pretty(self)?,
        )?;
        crate::files::write_bytes(&dir.join("report.md"), self.markdown())?;
        Ok(())
    }

    pub fn markdown(&self) -> String {
        let s = &self.settings;
        let mut md = String::new();
        let _ = writeln!(md, "# slotscope eval: {} with {}\n", s.env, s.encoder);
        let _ = writeln!(
            md,
            "Goal `{}`, step limit {}, re-plan every {} step(s), {}² renders; held-out seeds only \
             (≥ 10000, none seen in training). Successes in fewer than {TRIVIAL_STEPS} steps are \
             discarded as trivial.{}\n",
            s.goal,
            s.max_steps,
            s.replan_every,
            s.resolution,
            match (&self.shard, self.missing_seeds) {
                (Some(sh), _) => format!(" **Shard {sh}** — join with `slotscope merge`."),
                (None, 0) => String::new(),
                (None, n) => format!(" **Incomplete: {n} seed(s) not run.**"),
            }
        );
        if let Some(st) = &self.stability {
            let _ = writeln!(
                md,
                "**Success rate {:.1} ± {:.1} %** ({} run{} of `{}`: {}).\n",
                100.0 * st.mean,
                100.0 * st.std,
                st.success_rates.len(),
                if st.success_rates.len() == 1 { "" } else { "s" },
                st.checkpoint.display(),
                st.success_rates
                    .iter()
                    .map(|r| format!("{:.1} %", 100.0 * r))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        let _ = writeln!(
            md,
            "| block | checkpoint | seeds | episodes | trivial | SR | Idle | No-Grasp | Drop | Near-Miss | Unknown | steps/s | episodes/min | rendered steps |"
        );
        let _ = writeln!(
            md,
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
        );
        for b in &self.blocks {
            let sm = &b.summary;
            let seeds = match (b.block.seeds.first(), b.block.seeds.last()) {
                (Some(a), Some(z)) => format!("{a}–{z}"),
                _ => "–".into(),
            };
            let marker = if Some(&b.block.checkpoint) == self.best_checkpoint.as_ref()
                && b.block.name == "sweep"
            {
                " **best**"
            } else {
                ""
            };
            let fails: Vec<String> = sm.failures.iter().map(|(_, n)| n.to_string()).collect();
            let _ = writeln!(
                md,
                "| {}{marker} | `{}` | {seeds} | {} | {} | {}/{} = {:.1} % | {} | {:.1} | {:.2} | {}/{} |",
                b.block.name,
                b.block.checkpoint.display(),
                sm.episodes,
                sm.trivial,
                sm.successes,
                sm.counted,
                100.0 * sm.success_rate,
                fails.join(" | "),
                sm.steps_per_s,
                sm.episodes_per_min,
                sm.renders,
                sm.steps
            );
        }
        let _ = writeln!(
            md,
            "\nFailed episodes (the taxonomy's label and deciding step) are in `failures.rrd`; every \
             episode is in `report.json`. Throughput is one worker's (episode wall time summed); \
             only the steps a coming window needs are rendered."
        );
        md
    }
}

/// Joins shard reports: the same settings, each block's episodes united (no seed twice).
pub fn merge_reports(parts: Vec<Report>) -> Result<Report> {
    let Some(first) = parts.first() else {
        bail!("nothing to merge");
    };
    let settings = first.settings.clone();
    let mut blocks: Vec<BlockReport> = Vec::new();
    for r in &parts {
        if r.settings != settings {
            // Name the fields that differ (Settings serialises to a flat JSON object).
            let (a, b) = (
                serde_json::to_value(&settings)?,
                serde_json::to_value(&r.settings)?,
            );
            let differ: Vec<String> = a
                .as_object()
                .into_iter()
                .flatten()
                .filter(|(k, v)| b.get(k.as_str()) != Some(v))
                .map(|(k, v)| {
                    format!(
                        "{k} {v} vs {}",
                        b.get(k.as_str()).unwrap_or(&serde_json::Value::Null)
                    )
                })
                .collect();
            bail!(
                "the shard reports were made with different settings ({}): merge only shards of one `eval` command",
                differ.join("; ")
            );
        }
        for b in &r.blocks {
            match blocks.iter_mut().find(|m| m.block == b.block) {
                Some(m) => {
                    for e in &b.episodes {
                        if m.episodes.iter().any(|x| x.seed == e.seed) {
                            bail!(
                                "seed {} of block {:?} is in two shard reports: merge each shard once",
                                e.seed,
                                b.block.name
                            );
                        }
                        m.episodes.push(e.clone());
                    }
                }
                None => blocks.push(b.clone()),
            }
        }
    }
    Ok(Report::new(settings, None, blocks))
}

#[cfg(test)]
mod tests {
    use super::*;
    use slotscope_core::taxonomy::Label;

    fn block(name: &str, seeds: std::ops::Range<u64>, run: u64, wins: u64) -> BlockReport {
        let episodes = seeds
            .clone()
            .take(run as usize)
            .enumerate()
            .map(|(i, seed)| EpisodeResult {
                seed,
                steps: 100,
                success: (i as u64) < wins,
                trivial: false,
                label: if (i as u64) < wins {
                    Label::Success
                } else {
                    Label::NoGrasp
                },
                deciding_step: Some(50),
                min_tcp_to_goal: 0.1,
                first_grasp_step: None,
                end: "step-limit".into(),
                renders: 0,
                seconds: 0.0,
            })
            .collect();
        BlockReport {
            block: Block {
                name: name.into(),
                checkpoint: "ckpt_0010".into(),
                seeds: seeds.collect(),
            },
            episodes,
            summary: BlockSummary::of(&[]),
        }
    }

    /// What a study stopped in its second stability block leaves: the third block not begun.
    #[test]
    fn an_interrupted_eval_rates_only_the_blocks_it_began() {
        let settings = Settings {
            env: "PickCube-v1".into(),
            encoder: "state".into(),
            weights: "".into(),
            goal: GoalMode::TwoDApprox,
            resolution: 128,
            max_steps: 200,
            replan_every: 1,
            calibration: "".into(),
            thresholds: Thresholds::default(),
        };
        let r = Report::new(
            settings,
            None,
            vec![
                block("sweep", 0..4, 4, 1),
                block("run 1", 4..8, 4, 2),
                block("run 2", 8..12, 2, 1),
                block("run 3", 12..16, 0, 0),
            ],
        );
        let st = r.stability.as_ref().unwrap();
        assert_eq!(
            st.success_rates,
            [0.5, 0.5],
            "run 3 has no episode, so no rate"
        );
        assert_eq!(r.missing_seeds, 2 + 4);
        // A block of trivial successes only (under 10 steps) counts no episode either.
        let mut trivial = block("run 3", 12..16, 2, 2);
        trivial.episodes.iter_mut().for_each(|e| e.trivial = true);
        let mut blocks = r.blocks.clone();
        blocks[3] = trivial;
        let st = Report::new(r.settings.clone(), None, blocks)
            .stability
            .unwrap();
        assert_eq!(st.success_rates, [0.5, 0.5], "0 of 0 counted is no rate");
    }
}
