//! A study plan (`PLAN.toml`): arms (encoder × goal mode × env × training seed) under one
//! budget. Only the tokenization, the goal or the env differs between arms; the demos, the
//! policy preset, the epochs and the evaluation seeds are the same for all.

use crate::args::{parse_value, GoalArg, PolicyPreset, TokenNorm};
use crate::sim::EnvId;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use slotscope_core::encoders::EncoderKind;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    /// Shown in the report's title.
    pub name: String,
    pub budget: Budget,
    /// Per env id: the `slotscope frames` folder the pixel arms encode (relative folders are
    /// the checkout's, as every path in a plan).
    #[serde(default)]
    pub frames: BTreeMap<String, PathBuf>,
    /// Per env id: the `slotscope demos` folder the `state` arms replay.
    #[serde(default)]
    pub demos: BTreeMap<String, PathBuf>,
    /// Encoder weights for the pixel arms (default: the bundled spot-small, which `global`,
    /// `grid-4x4` and `dense` pool).
    pub weights: Option<PathBuf>,
    /// Another study's folder (runs/study/<its plan>) whose finished runs of the same arm
    /// names this plan scores instead of training again (a larger evaluation): each `run/` is
    /// hard-linked in. Its plan (the `plan.toml` it keeps) must match this one's training
    /// budget and arms; only the evaluation may differ.
    pub trained_in: Option<PathBuf>,
    #[serde(rename = "arm")]
    pub arms: Vec<Arm>,
}

/// One budget for every arm: what makes the comparison fair.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Budget {
    /// The first N demos (seed order) of each env's folder.
    pub demos: usize,
    pub epochs: u32,
    pub save_every: u32,
    /// `train --config` (tiny, small, paper).
    pub preset: String,
    pub batch_size: usize,
    #[serde(default = "default_lr")]
    pub lr: f64,
    /// `train --normalize-tokens` (auto, on, off): one setting for all arms.
    #[serde(default = "default_norm")]
    pub normalize_tokens: String,
    /// Seeds 10000.. the checkpoint sweep uses (never a reported block).
    pub sweep_episodes: u64,
    /// Stability blocks after the sweep block, each `block_episodes` seeds.
    pub blocks: u64,
    pub block_episodes: u64,
    pub max_steps: u32,
    /// `eval --workers`.
    #[serde(default = "one")]
    pub workers: usize,
}

fn default_lr() -> f64 {
    1e-3
}
fn default_norm() -> String {
    "on".into()
}
fn one() -> usize {
    1
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Arm {
    /// Folder name under `OUT/arms/` and the report's row.
    pub name: String,
    pub encoder: String,
    pub goal: String,
    #[serde(default = "pick")]
    pub env: String,
    /// Training seed.
    #[serde(default)]
    pub seed: u64,
    /// Overrides the budget's batch size (the dense arm's 392 tokens per frame).
    pub batch_size: Option<usize>,
}

fn pick() -> String {
    "PickCube-v1".into()
}

impl Plan {
    pub fn load(path: &Path) -> Result<Plan> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read the study plan {}", path.display()))?;
        let mut plan: Plan = toml::from_str(&text).with_context(|| {
            format!("bad study plan {} (see docs/study/*.toml)", path.display())
        })?;
        // Relative folders are the checkout's (`data/frames/…`), wherever the study is started.
        let root = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = crate::assets::path(&p.to_string_lossy());
            }
        };
        plan.frames.values_mut().for_each(root);
        plan.demos.values_mut().for_each(root);
        plan.weights.iter_mut().for_each(root);
        plan.trained_in.iter_mut().for_each(root);
        plan.check(path)?;
        Ok(plan)
    }

    /// Everything checkable before the first job starts.
    fn check(&self, path: &Path) -> Result<()> {
        let p = path.display();
        let b = &self.budget;
        if b.demos == 0 || b.epochs == 0 || b.save_every == 0 || b.batch_size == 0 {
            bail!("{p}: budget.demos, epochs, save_every and batch_size must be ≥ 1");
        }
        if b.sweep_episodes == 0 || b.blocks == 0 || b.block_episodes == 0 || b.max_steps == 0 {
            bail!("{p}: budget.sweep_episodes, blocks, block_episodes and max_steps must be ≥ 1");
        }
        if !(b.lr.is_finite() && b.lr > 0.0) {
            bail!("{p}: budget.lr must be a positive finite number");
        }
        parse_value::<PolicyPreset>("budget.preset", &b.preset).with_context(|| p.to_string())?;
        parse_value::<TokenNorm>("budget.normalize_tokens", &b.normalize_tokens)
            .with_context(|| p.to_string())?;
        if self.arms.is_empty() {
            bail!("{p}: no [[arm]]");
        }
        let mut names = std::collections::BTreeSet::new();
        for a in &self.arms {
            if !names.insert(&a.name) || a.name.is_empty() || a.name.contains('/') {
                bail!(
                    "{p}: arm name {:?} is empty, has a '/' or is used twice",
                    a.name
                );
            }
            let kind = a.kind().with_context(|| format!("{p}: arm {}", a.name))?;
            let arm = || format!("{p}: arm {}", a.name);
            parse_value::<GoalArg>("goal", &a.goal).with_context(arm)?;
            parse_value::<EnvId>("env", &a.env).with_context(arm)?;
            if a.batch_size == Some(0) {
                bail!("{}: batch_size must be ≥ 1", arm());
            }
            let (table, what) = match kind {
                EncoderKind::State => (&self.demos, "demos"),
                _ => (&self.frames, "frames"),
            };
            if !table.contains_key(&a.env) {
                bail!("{p}: arm {} needs [{what}] \"{}\" = FOLDER", a.name, a.env);
            }
        }
        Ok(())
    }
}

impl Plan {
    /// `trained_in`: checks that its plan trains exactly as this one would, so that scoring
    /// its runs is this plan's arms and budget.
    pub fn check_trained_in(&self, path: &Path) -> Result<()> {
        let Some(dir) = &self.trained_in else {
            return Ok(());
        };
        let p = path.display();
        let theirs = dir.join("plan.toml");
        if !theirs.is_file() {
            bail!(
                "{p}: trained_in {}: no plan.toml there (a study writes it when it runs): run its plan first",
                dir.display()
            );
        }
        let other = Plan::load(&theirs)?;
        if other.trained_in.is_some() {
            bail!(
                "{p}: trained_in {}: that study scores runs of yet another one: name the study that trained them",
                dir.display()
            );
        }
        if self.budget.training() != other.budget.training() || self.weights != other.weights {
            bail!(
                "{p}: trained_in {}: its training budget or weights differ from this plan's \
                 (demos, epochs, save_every, preset, batch_size, lr, normalize_tokens, weights must be equal)",
                dir.display()
            );
        }
        for arm in &self.arms {
            match other.arms.iter().find(|o| o.name == arm.name) {
                Some(o) if o.key() == arm.key() => {}
                Some(_) => bail!(
                    "{p}: arm {}: trained_in {} has an arm of that name with another encoder, goal, env, seed or batch size",
                    arm.name,
                    dir.display()
                ),
                None => bail!(
                    "{p}: arm {}: trained_in {} has no arm of that name",
                    arm.name,
                    dir.display()
                ),
            }
        }
        Ok(())
    }

    /// A rerun into a study folder that holds results: its stages are skipped where their
    /// files exist, so the budget (but `workers`), the weights and every arm kept from the
    /// earlier plan (`OUT/plan.toml`) must be as they were; arms may be added.
    pub fn check_same_study(&self, path: &Path, earlier: &Plan, out: &Path) -> Result<()> {
        let refuse = |what: String| {
            bail!(
                "{}: {what} differ from the plan {} ran with ({}): give another --out, or put the plan back",
                path.display(),
                out.display(),
                out.join("plan.toml").display()
            )
        };
        match self.differs_from(earlier, self.weights == earlier.weights) {
            Some(what) => refuse(what),
            None => Ok(()),
        }
    }

    /// `study --report --merge`: a report.json this plan wrote in another checkout (another
    /// machine's, or a folder since lost) must have been run under this budget (but
    /// `workers`), these weights (the same file inside its checkout) and these arms.
    pub fn check_mergeable(&self, path: &Path, theirs: &Plan, from: &Path) -> Result<()> {
        let in_checkout = |w: &Path| {
            w.strip_prefix(crate::assets::root())
                .map(Path::to_path_buf)
                .unwrap_or_else(|_| w.to_path_buf())
        };
        let same_weights = match (&self.weights, &theirs.weights) {
            (Some(a), Some(b)) => b.ends_with(in_checkout(a)),
            (a, b) => a == b,
        };
        let differs = match theirs.name == self.name {
            false => Some(format!("the plan names ({:?} there)", theirs.name)),
            true => self.differs_from(theirs, same_weights),
        };
        match differs {
            Some(what) => bail!(
                "--merge {}: {what} differ from {}'s: merge only reports this plan wrote",
                from.display(),
                path.display()
            ),
            None => Ok(()),
        }
    }

    /// What differs from `other` in the budget (but `workers`), the weights and the arms of
    /// one name in both; `None` when their results can stand for each other.
    fn differs_from(&self, other: &Plan, same_weights: bool) -> Option<String> {
        let (a, b) = (&self.budget, &other.budget);
        if a.training() != b.training() || a.evaluation() != b.evaluation() {
            return Some("the budget's values".into());
        }
        if !same_weights {
            return Some("the weights".into());
        }
        self.arms.iter().find_map(|arm| {
            let o = other.arms.iter().find(|o| o.name == arm.name)?;
            (o.key() != arm.key())
                .then(|| format!("arm {}'s encoder, goal, env, seed or batch size", arm.name))
        })
    }
}

impl Budget {
    /// What decides a trained run.
    fn training(&self) -> (usize, u32, u32, &str, usize, u64, &str) {
        (
            self.demos,
            self.epochs,
            self.save_every,
            &self.preset,
            self.batch_size,
            self.lr.to_bits(),
            &self.normalize_tokens,
        )
    }

    /// What decides the scores of a run (`workers` only splits the work).
    fn evaluation(&self) -> (u64, u64, u64, u32) {
        (
            self.sweep_episodes,
            self.blocks,
            self.block_episodes,
            self.max_steps,
        )
    }
}

impl Arm {
    /// What decides an arm's run besides the budget.
    fn key(&self) -> (&str, &str, &str, u64, Option<usize>) {
        (
            &self.encoder,
            &self.goal,
            &self.env,
            self.seed,
            self.batch_size,
        )
    }

    pub fn kind(&self) -> Result<EncoderKind> {
        EncoderKind::parse(&self.encoder).with_context(|| {
            let ids: Vec<&str> = EncoderKind::ALL.iter().map(|k| k.id()).collect();
            format!(
                "unknown encoder {:?} (one of {})",
                self.encoder,
                ids.join(", ")
            )
        })
    }

    /// The paper's success rate (mean, std; percent) for this arm's analogue, where it has one:
    /// Table I (PickCube-v1, 2D approx goal), the grounding ablation, StackCube-v1.
    pub fn paper(&self) -> Option<(f64, Option<f64>)> {
        let kind = self.kind().ok()?;
        match (self.env.as_str(), kind, self.goal.as_str()) {
            ("PickCube-v1", EncoderKind::SpotSmall | EncoderKind::Spot, "2d-approx") => {
                Some((55.0, Some(2.9)))
            }
            ("PickCube-v1", EncoderKind::Global | EncoderKind::DinoCls, "2d-approx") => {
                Some((32.6, Some(1.5)))
            }
            ("PickCube-v1", EncoderKind::Grid4x4 | EncoderKind::Dino4x4, "2d-approx") => {
                Some((31.7, Some(3.0)))
            }
            ("PickCube-v1", EncoderKind::Dense | EncoderKind::DinoDense, "2d-approx") => {
                Some((1.0, None))
            }
            ("PickCube-v1", EncoderKind::SpotSmall | EncoderKind::Spot, "none") => {
                Some((31.0, Some(2.8)))
            }
            ("PickCube-v1", EncoderKind::SpotSmall | EncoderKind::Spot, "2d-exact") => {
                Some((58.7, Some(3.4)))
            }
            ("PickCube-v1", EncoderKind::SpotSmall | EncoderKind::Spot, "3d-oracle") => {
                Some((71.7, Some(4.1)))
            }
            ("StackCube-v1", EncoderKind::SpotSmall | EncoderKind::Spot, _) => {
                Some((5.3, Some(2.2)))
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every committed plan under docs/study/ loads and passes the checks a study runs before
    /// its first job (the join files, with `[[section]]`s, are `--join`'s and tested there).
    #[test]
    fn committed_plans_load() {
        let dir = crate::assets::path("docs/study");
        let mut plans = 0;
        for e in std::fs::read_dir(&dir).unwrap().flatten() {
            let p = e.path();
            if p.extension().is_none_or(|x| x != "toml") {
                continue;
            }
            if !std::fs::read_to_string(&p).unwrap().contains("[[section]]") {
                let plan = Plan::load(&p).unwrap_or_else(|e| panic!("{e:#}"));
                assert!(!plan.arms.is_empty(), "{}", p.display());
                plans += 1;
            }
        }
        assert!(plans >= 10, "only {plans} plans under {}", dir.display());
    }
}
