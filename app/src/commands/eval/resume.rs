//! Resuming an evaluation: the episodes an earlier run of the same settings finished (its
//! `episodes.jsonl`) are kept and not run again; its failures and trajectories are kept
//! beside the new ones and joined at the end. A run with other settings is refused.

use super::report::EpisodeLine;
use super::{BlockReport, Plan, Settings};
use anyhow::{bail, Context, Result};
use slotscope_core::evaluation::EpisodeResult;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// `(block, checkpoint, seed)`: one episode of a plan.
type Key = (String, PathBuf, u64);

/// What an earlier run in `--out` left: its finished episodes, and its failures and
/// trajectory files moved aside to be joined with the new ones.
#[derive(Default)]
pub struct Earlier {
    episodes: HashMap<Key, EpisodeResult>,
    /// `failures.rrd` files of earlier runs, appended to the new one.
    pub failures: Vec<PathBuf>,
    /// `episodes.h5` files of earlier runs, merged with the new trajectories.
    pub trajectories: Vec<PathBuf>,
}

/// Reads `out/episodes.jsonl` of an earlier run with these settings (nothing when `restart`
/// or when there is none). A torn last line (a kill inside a write) is dropped; the file is
/// rewritten with the whole lines only, so the new run appends after them.
pub fn open(out: &Path, settings: &Settings, restart: bool) -> Result<Earlier> {
    let jsonl = out.join("episodes.jsonl");
    let saved = out.join("settings.json");
    if restart || !jsonl.is_file() {
        return Ok(Earlier::default());
    }
    let text = std::fs::read_to_string(&jsonl)
        .with_context(|| format!("cannot read {}", jsonl.display()))?;
    let mut lines = Vec::new();
    let mut episodes = HashMap::new();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        // Only a torn last line can fail to parse (lines are flushed whole).
        let Ok(e) = serde_json::from_str::<EpisodeLine>(line) else {
            continue;
        };
        lines.push(line);
        episodes.insert((e.block, e.checkpoint, e.result.seed), e.result);
    }
    if episodes.is_empty() {
        return Ok(Earlier::default());
    }
    let theirs: Option<Settings> = std::fs::read_to_string(&saved)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    if theirs.as_ref() != Some(settings) {
        bail!(
            "--out {} holds {} episodes of an evaluation with other settings (see its settings.json): \
             pass --restart to start over there, or choose another --out",
            out.display(),
            episodes.len()
        );
    }
    crate::files::write_bytes(&jsonl, lines.join("\n") + "\n")?;
    let mut earlier = Earlier {
        episodes,
        ..Earlier::default()
    };
    // Earlier failures and trajectories move aside under a fresh number: the new run writes
    // failures.rrd and episodes.h5 again and joins them at the end.
    let n = (0..)
        .find(|k| !out.join(format!("earlier-{k}")).exists())
        .expect("a free name");
    let aside = out.join(format!("earlier-{n}"));
    std::fs::create_dir_all(&aside)?;
    for name in ["failures.rrd", "episodes.h5", "episodes.json"] {
        if out.join(name).is_file() {
            std::fs::rename(out.join(name), aside.join(name))?;
        }
    }
    for k in 0..=n {
        let dir = out.join(format!("earlier-{k}"));
        if dir.join("failures.rrd").is_file() {
            earlier.failures.push(dir.join("failures.rrd"));
        }
        if dir.join("episodes.h5").is_file() && dir.join("episodes.json").is_file() {
            earlier.trajectories.push(dir.join("episodes.h5"));
        }
    }
    Ok(earlier)
}

/// A short stable name of a block (name and checkpoint), the last part of its episodes'
/// recording ids (`{env}-seed{seed}-{run}-{tag}`).
pub fn episode_tag(block: &str, checkpoint: &Path) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    h.update(block.as_bytes());
    h.update([0]);
    h.update(checkpoint.to_string_lossy().as_bytes());
    h.finalize()[..6]
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Writes the settings a later run must match.
pub fn save_settings(out: &Path, settings: &Settings) -> Result<()> {
    crate::files::write_bytes(
        &out.join("settings.json"),
        serde_json::to_string_pretty(settings)?,
    )
}

impl Earlier {
    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    /// Whether an earlier run's recording (by its id) belongs to an episode kept here: the
    /// one of an episode killed before it was marked done is dropped, as that episode runs
    /// again. Ids without a tag (older files) are kept.
    pub fn keeps_recording(&self, recording_id: &str) -> bool {
        let Some(rest) = recording_id.rsplit_once("-seed").map(|(_, r)| r) else {
            return true;
        };
        let (Some((seed, _)), Some((_, tag))) = (rest.split_once('-'), rest.rsplit_once('-'))
        else {
            return true;
        };
        let Ok(seed) = seed.parse::<u64>() else {
            return true;
        };
        if tag.len() != 12 || !tag.bytes().all(|b| b.is_ascii_hexdigit()) {
            return true;
        }
        self.episodes
            .keys()
            .any(|(b, c, s)| *s == seed && episode_tag(b, c) == tag)
    }

    pub fn done(&self, block: &str, checkpoint: &Path, seed: u64) -> bool {
        self.episodes
            .contains_key(&(block.to_owned(), checkpoint.to_owned(), seed))
    }

    /// The plan without the episodes already finished.
    pub fn remaining(&self, plan: &Plan) -> Plan {
        let mut plan = plan.clone();
        for b in &mut plan.blocks {
            let (name, ckpt) = (b.name.clone(), b.checkpoint.clone());
            b.seeds.retain(|&s| !self.done(&name, &ckpt, s));
        }
        plan
    }

    /// The phase's block reports with the earlier episodes of the same blocks added (the
    /// report sorts and summarises them); `plan` has every block, with all its seeds.
    pub fn complete(&self, plan: &Plan, new: Vec<BlockReport>) -> Vec<BlockReport> {
        plan.blocks
            .iter()
            .map(|b| {
                let mut episodes: Vec<EpisodeResult> = b
                    .seeds
                    .iter()
                    .filter_map(|&s| {
                        self.episodes
                            .get(&(b.name.clone(), b.checkpoint.clone(), s))
                            .cloned()
                    })
                    .collect();
                let mut summary = slotscope_core::evaluation::BlockSummary::of(&[]);
                if let Some(r) = new
                    .iter()
                    .find(|r| r.block.name == b.name && r.block.checkpoint == b.checkpoint)
                {
                    episodes.extend(r.episodes.iter().cloned());
                    summary = r.summary.clone();
                }
                BlockReport {
                    block: b.clone(),
                    episodes,
                    summary,
                }
            })
            .collect()
    }
}
