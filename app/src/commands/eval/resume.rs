//! Resuming an evaluation: the episodes an earlier run of the same settings finished (its
//! `episodes.jsonl`, and its `--workers`' own files when it was killed inside a phase) are
//! kept and not run again; its failures and trajectories are kept beside the new ones and
//! joined at the end. A run with other settings is refused.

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
    /// The run id of each failed episode's recording, where its line names it.
    runs: HashMap<Key, String>,
    /// `failures.rrd` files of earlier runs, appended to the new one.
    pub failures: Vec<PathBuf>,
    /// `episodes.h5` files of earlier runs, merged with the new trajectories.
    pub trajectories: Vec<PathBuf>,
}

/// Reads `out/episodes.jsonl` of an earlier run with these settings, and the episodes its
/// `--workers` had finished when it was killed inside a phase (their `workers/` folders, not
/// yet merged); nothing when `restart` (which clears what the earlier runs left) or when
/// there is none. A torn last line (a kill inside a write) is dropped; the file is rewritten
/// with the whole lines of both, so the new run appends after them.
pub fn open(out: &Path, settings: &Settings, restart: bool) -> Result<Earlier> {
    if restart {
        discard(out)?;
        return Ok(Earlier::default());
    }
    let jsonl = out.join("episodes.jsonl");
    let mut lines = Vec::new();
    let mut episodes = HashMap::new();
    let mut runs = HashMap::new();
    let mut add = |text: &str, lines: &mut Vec<String>| {
        let mut added = 0;
        for line in text.lines().filter(|l| !l.trim().is_empty()) {
            // Only a torn last line can fail to parse (lines are flushed whole).
            let Ok(e) = serde_json::from_str::<EpisodeLine>(line) else {
                continue;
            };
            let key = (e.block, e.checkpoint, e.result.seed);
            if !episodes.contains_key(&key) {
                if let Some(run) = e.run {
                    runs.insert(key.clone(), run);
                }
                episodes.insert(key, e.result);
                lines.push(line.to_owned());
                added += 1;
            }
        }
        added
    };
    if jsonl.is_file() {
        let text = std::fs::read_to_string(&jsonl)
            .with_context(|| format!("cannot read {}", jsonl.display()))?;
        if add(&text, &mut lines) > 0 {
            let theirs: Option<Settings> = std::fs::read_to_string(out.join("settings.json"))
                .ok()
                .and_then(|t| serde_json::from_str(&t).ok());
            if theirs.as_ref() != Some(settings) {
                bail!(other_settings(out, &out.join("settings.json"), lines.len()));
            }
        }
    }
    let workers = worker_dirs(out);
    for (dir, plan) in &workers {
        let Ok(text) = std::fs::read_to_string(dir.join("episodes.jsonl")) else {
            continue;
        };
        if add(&text, &mut lines) > 0 {
            let theirs: Option<Plan> = std::fs::read_to_string(plan)
                .ok()
                .and_then(|t| serde_json::from_str(&t).ok());
            if theirs.as_ref().map(|p| &p.settings) != Some(settings) {
                bail!(other_settings(out, plan, lines.len()));
            }
        }
    }
    // An episode is kept only with its trajectory: one a kill tore (HDF5 is not crash-safe)
    // runs again, and what its run left moves aside all the same.
    let mut torn = Vec::new();
    if !episodes.is_empty() {
        let mut whole = std::collections::HashSet::new();
        for h5 in trajectory_parts(out) {
            whole.extend(crate::sim::trajectory::readable(&h5)?);
        }
        torn = episodes
            .keys()
            .filter(|(_, c, s)| !whole.contains(&(*s, c.to_string_lossy().into_owned())))
            .cloned()
            .collect::<Vec<Key>>();
        if !torn.is_empty() {
            eprintln!(
                "resuming: {} finished episode(s) in {} have no readable trajectory and run again",
                torn.len(),
                out.display()
            );
            lines.retain(|l| {
                serde_json::from_str::<EpisodeLine>(l)
                    .is_ok_and(|e| !torn.contains(&(e.block, e.checkpoint, e.result.seed)))
            });
            for k in &torn {
                episodes.remove(k);
                runs.remove(k);
            }
        }
    }
    if episodes.is_empty() && torn.is_empty() {
        return Ok(Earlier::default());
    }
    crate::files::write_bytes(
        &jsonl,
        lines.iter().map(|l| format!("{l}\n")).collect::<String>(),
    )?;
    let mut earlier = Earlier {
        episodes,
        runs,
        ..Earlier::default()
    };
    // Earlier failures and trajectories move aside under a fresh number, the workers' folders
    // with them: the new run writes failures.rrd and episodes.h5 again and joins them at the
    // end. A kill in between leaves the folders to the next run, which reads them again.
    let n = (0..)
        .find(|k| !out.join(format!("earlier-{k}")).exists())
        .expect("a free name");
    let aside = out.join(format!("earlier-{n}"));
    std::fs::create_dir_all(&aside)?;
    for name in OWN_FILES {
        if out.join(name).is_file() {
            std::fs::rename(out.join(name), aside.join(name))?;
        }
    }
    for (dir, _) in &workers {
        let name = dir.file_name().unwrap_or_default().to_string_lossy();
        std::fs::rename(dir, aside.join(format!("worker-{name}")))
            .with_context(|| format!("cannot move {} aside", dir.display()))?;
    }
    for k in 0..=n {
        let dir = out.join(format!("earlier-{k}"));
        if dir.join("failures.rrd").is_file() {
            earlier.failures.push(dir.join("failures.rrd"));
        }
        for w in sub_dirs(&dir, "worker-") {
            if w.join("failures.rrd").is_file() {
                earlier.failures.push(w.join("failures.rrd"));
            }
        }
    }
    earlier.trajectories = trajectory_parts(out);
    Ok(earlier)
}

/// What a run writes in `--out` itself and a resume moves aside: `episodes-new` is the
/// trajectory file of a resumed run, joined with the earlier ones when it ends.
const OWN_FILES: [&str; 5] = [
    "failures.rrd",
    "episodes.h5",
    "episodes.json",
    "episodes-new.h5",
    "episodes-new.json",
];

/// The trajectory files (`.h5` with their `.json`) earlier runs left in `out`, oldest
/// first: those moved aside (`earlier-N`, their workers' folders), then those not yet moved
/// (a killed run's own and its workers').
fn trajectory_parts(out: &Path) -> Vec<PathBuf> {
    let mut dirs = Vec::new();
    for k in 0.. {
        let dir = out.join(format!("earlier-{k}"));
        if !dir.is_dir() {
            break;
        }
        dirs.push(dir.clone());
        dirs.extend(sub_dirs(&dir, "worker-"));
    }
    dirs.push(out.to_owned());
    dirs.extend(sub_dirs(&out.join("workers"), ""));
    dirs.iter()
        .flat_map(|d| ["episodes.h5", "episodes-new.h5"].map(|f| d.join(f)))
        .filter(|h5| h5.is_file() && h5.with_extension("json").is_file())
        .collect()
}

/// The folders in `dir` whose names start with `prefix`, sorted.
fn sub_dirs(dir: &Path, prefix: &str) -> Vec<PathBuf> {
    let mut sub: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.path().is_dir() && e.file_name().to_string_lossy().starts_with(prefix))
        .map(|e| e.path())
        .collect();
    sub.sort();
    sub
}

fn other_settings(out: &Path, saved: &Path, n: usize) -> String {
    format!(
        "--out {} holds {n} episodes of an evaluation with other settings (see {}): \
         pass --restart to start over there, or choose another --out",
        out.display(),
        saved.display()
    )
}

/// The `workers/{phase}-{i}` folders in `out`, each with its phase's plan (`plan-{phase}.json`).
fn worker_dirs(out: &Path) -> Vec<(PathBuf, PathBuf)> {
    let mut dirs: Vec<(PathBuf, PathBuf)> = std::fs::read_dir(out.join("workers"))
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.path().is_dir())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let (phase, _) = name.split_once('-')?;
            Some((e.path(), out.join(format!("plan-{phase}.json"))))
        })
        .collect();
    dirs.sort();
    dirs
}

/// `--restart`: what earlier runs left for a resume (their moved-aside files, the workers'
/// folders and plans) goes, so that no later resume joins it with the new run's.
fn discard(out: &Path) -> Result<()> {
    for e in std::fs::read_dir(out).into_iter().flatten().flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let path = e.path();
        if (name.starts_with("earlier-") || name == "workers") && path.is_dir() {
            std::fs::remove_dir_all(&path)
                .with_context(|| format!("--restart: cannot remove {}", path.display()))?;
        } else if name.starts_with("plan-") && name.ends_with(".json") {
            std::fs::remove_file(&path)
                .with_context(|| format!("--restart: cannot remove {}", path.display()))?;
        }
    }
    Ok(())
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

    /// Whether an earlier run's recording (by its id, `{env}-seed{seed}-{run}-{tag}`)
    /// belongs to an episode kept here: the recording of the run its line names, not that
    /// of an earlier try killed before it was marked done (which ran again). Lines that name
    /// no run (older files) keep every recording of their episode; ids without a tag too.
    pub fn keeps_recording(&self, recording_id: &str) -> bool {
        let Some(rest) = recording_id.rsplit_once("-seed").map(|(_, r)| r) else {
            return true;
        };
        let (Some((seed, middle)), Some((_, tag))) = (rest.split_once('-'), rest.rsplit_once('-'))
        else {
            return true;
        };
        let Ok(seed) = seed.parse::<u64>() else {
            return true;
        };
        if tag.len() != 12 || !tag.bytes().all(|b| b.is_ascii_hexdigit()) {
            return true;
        }
        let run = middle.rsplit_once('-').map_or(middle, |(r, _)| r);
        self.episodes
            .keys()
            .filter(|(b, c, s)| *s == seed && episode_tag(b, c) == tag)
            .any(|k| self.runs.get(k).is_none_or(|r| r == run))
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
