//! The paper's evaluation arithmetic: held-out seed blocks, trivial-success discard,
//! success rates, the sweep's best checkpoint and the stability runs' mean ± std.
//! Pure: the episodes themselves are run by the app.

use crate::taxonomy::{Classification, Label};
use serde::{Deserialize, Serialize};

/// Evaluation seeds start here; training uses 0 … 9999.
pub const FIRST_EVAL_SEED: u64 = 10_000;
/// Episodes that end (in success) in fewer steps than this are discarded as trivial: the
/// initial placement already satisfied the task.
pub const TRIVIAL_STEPS: u32 = 10;

/// One evaluated episode, as the JSON report stores it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    pub seed: u64,
    pub steps: u32,
    pub success: bool,
    /// A success in fewer than [`TRIVIAL_STEPS`] steps: not counted in the success rate.
    pub trivial: bool,
    /// The taxonomy label (`Success` for successes).
    pub label: Label,
    /// The step of the deciding event (the drop, the closest approach, the success).
    pub deciding_step: Option<usize>,
    pub min_tcp_to_goal: f64,
    pub first_grasp_step: Option<usize>,
    /// Why the episode stopped: `success`, `step-limit`.
    pub end: String,
    /// Steps whose cameras were rendered (only those a window needs; 0 for `state`).
    #[serde(default)]
    pub renders: u64,
    /// Wall time of the episode (simulation, rendering, encoding, policy).
    #[serde(default)]
    pub seconds: f64,
}

impl EpisodeResult {
    pub fn new(seed: u64, steps: u32, success: bool, c: &Classification, end: &str) -> Self {
        Self::timed(seed, steps, success, c, end, 0, 0.0)
    }

    /// With the episode's render count and wall time, for the throughput figures.
    pub fn timed(
        seed: u64,
        steps: u32,
        success: bool,
        c: &Classification,
        end: &str,
        renders: u64,
        seconds: f64,
    ) -> Self {
        EpisodeResult {
            seed,
            steps,
            success,
            trivial: success && steps < TRIVIAL_STEPS,
            label: c.label,
            deciding_step: c.deciding_step,
            min_tcp_to_goal: c.min_tcp_to_goal,
            first_grasp_step: c.first_grasp_step,
            end: end.to_owned(),
            renders,
            seconds,
        }
    }
}

/// The success rate of one block of episodes, trivial successes left out.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BlockSummary {
    pub episodes: usize,
    pub trivial: usize,
    /// Episodes that count: `episodes - trivial`.
    pub counted: usize,
    pub successes: usize,
    /// `successes / counted` (0 when nothing counts).
    pub success_rate: f64,
    /// Failed episodes per taxonomy label, in the taxonomy's priority order.
    pub failures: Vec<(Label, usize)>,
    /// Control steps, rendered steps and episode seconds summed over the block's episodes
    /// (one worker's time: with `--workers N` the block's wall time is about 1/N of it).
    #[serde(default)]
    pub steps: u64,
    #[serde(default)]
    pub renders: u64,
    #[serde(default)]
    pub seconds: f64,
    /// Throughput of one worker: `steps / seconds`, `60 · episodes / seconds`.
    #[serde(default)]
    pub steps_per_s: f64,
    #[serde(default)]
    pub episodes_per_min: f64,
}

impl BlockSummary {
    pub fn of(episodes: &[EpisodeResult]) -> BlockSummary {
        let trivial = episodes.iter().filter(|e| e.trivial).count();
        let counted = episodes.len() - trivial;
        let successes = episodes.iter().filter(|e| e.success && !e.trivial).count();
        let failures = Label::ALL
            .iter()
            .filter(|l| **l != Label::Success)
            .map(|l| {
                (
                    *l,
                    episodes
                        .iter()
                        .filter(|e| !e.success && e.label == *l)
                        .count(),
                )
            })
            .collect();
        let steps: u64 = episodes.iter().map(|e| e.steps as u64).sum();
        let seconds: f64 = episodes.iter().map(|e| e.seconds).sum();
        let per_s = |x: f64| if seconds > 0.0 { x / seconds } else { 0.0 };
        BlockSummary {
            episodes: episodes.len(),
            trivial,
            counted,
            successes,
            success_rate: if counted == 0 {
                0.0
            } else {
                successes as f64 / counted as f64
            },
            failures,
            steps,
            renders: episodes.iter().map(|e| e.renders).sum(),
            seconds,
            steps_per_s: per_s(steps as f64),
            episodes_per_min: per_s(60.0 * episodes.len() as f64),
        }
    }
}

/// Mean and (population, as numpy's default) standard deviation of the runs' success rates.
pub fn mean_std(rates: &[f64]) -> (f64, f64) {
    if rates.is_empty() {
        return (0.0, 0.0);
    }
    let n = rates.len() as f64;
    let mean = rates.iter().sum::<f64>() / n;
    let var = rates.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// Mean and sample standard deviation (n − 1; NaN for fewer than two values) of per-seed
/// means: the spread between training seeds, where a few seeds estimate the spread of all
/// (the population std of [`mean_std`], right for a checkpoint's fixed blocks, would
/// understate it by √((n − 1)/n)).
pub fn mean_sample_std(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    if values.len() < 2 {
        return (mean, f64::NAN);
    }
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

/// The median of `v`: the mean of the middle two for an even count, NaN when empty or when
/// any value is NaN.
pub fn median(mut v: Vec<f64>) -> f64 {
    if v.iter().any(|x| x.is_nan()) {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// The index of the best success rate; ties go to the later (longer-trained) checkpoint.
pub fn best(rates: &[f64]) -> Option<usize> {
    rates
        .iter()
        .enumerate()
        .fold(None, |acc: Option<(usize, f64)>, (i, &r)| match acc {
            Some((_, b)) if b > r => acc,
            _ => Some((i, r)),
        })
        .map(|(i, _)| i)
}

/// `count` consecutive seeds from `first`, refusing any below [`FIRST_EVAL_SEED`] or seen
/// in training.
pub fn held_out_block(first: u64, count: u64, training: &[u64]) -> Result<Vec<u64>, String> {
    if first < FIRST_EVAL_SEED {
        return Err(format!(
            "evaluation seeds start at {FIRST_EVAL_SEED} (0–9999 are training seeds): got first seed {first}"
        ));
    }
    let seeds: Vec<u64> = (first..first + count).collect();
    if let Some(s) = seeds.iter().find(|s| training.contains(s)) {
        return Err(format!(
            "seed {s} was a training seed of this run (seeds.json): evaluation refuses seeds the policy saw"
        ));
    }
    Ok(seeds)
}

/// Shard `i` of `n` of `items`: contiguous, sizes differing by at most one.
pub fn shard<T: Clone>(items: &[T], i: usize, n: usize) -> Vec<T> {
    let (len, n) = (items.len(), n.max(1));
    let start = i * len / n;
    let end = (i + 1) * len / n;
    items[start.min(len)..end.min(len)].to_vec()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_of_odd_even_empty_and_nan() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median(Vec::new()).is_nan());
        assert!(median(vec![1.0, f64::NAN]).is_nan());
    }

    fn ep(seed: u64, steps: u32, success: bool, label: Label) -> EpisodeResult {
        EpisodeResult {
            seed,
            steps,
            success,
            trivial: success && steps < TRIVIAL_STEPS,
            label,
            deciding_step: None,
            min_tcp_to_goal: 0.2,
            first_grasp_step: None,
            end: String::new(),
            renders: 0,
            seconds: 1.0,
        }
    }

    #[test]
    fn trivial_successes_are_discarded_and_counted() {
        let eps = [
            ep(10000, 4, true, Label::Success),  // trivial
            ep(10001, 9, true, Label::Success),  // trivial (fewer than 10)
            ep(10002, 10, true, Label::Success), // counts
            ep(10003, 200, false, Label::NoGrasp),
            ep(10004, 3, false, Label::Idle), // short but failed: counts
        ];
        let s = BlockSummary::of(&eps);
        assert_eq!(
            (s.episodes, s.trivial, s.counted, s.successes),
            (5, 2, 3, 1)
        );
        assert!((s.success_rate - 1.0 / 3.0).abs() < 1e-12);
        let count = |l| s.failures.iter().find(|(x, _)| *x == l).unwrap().1;
        assert_eq!(
            (
                count(Label::NoGrasp),
                count(Label::Idle),
                count(Label::Drop)
            ),
            (1, 1, 0)
        );
    }

    #[test]
    fn stability_is_mean_and_population_std() {
        let (m, s) = mean_std(&[0.3, 0.32, 0.34]);
        assert!((m - 0.32).abs() < 1e-12 && (s - (0.0008f64 / 3.0).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn between_seeds_is_mean_and_sample_std() {
        let (m, s) = mean_sample_std(&[13.7, 6.7, 45.7]);
        assert!((m - 22.033_333_333_333_33).abs() < 1e-9, "{m}");
        assert!((s - 20.792_626_898_334_26).abs() < 1e-9, "{s}");
        let (m, s) = mean_sample_std(&[5.0]);
        assert!(m == 5.0 && s.is_nan());
    }

    #[test]
    fn best_prefers_the_later_checkpoint_on_ties() {
        assert_eq!(best(&[0.1, 0.4, 0.4, 0.2]), Some(2));
        assert_eq!(best(&[]), None);
    }

    #[test]
    fn training_and_low_seeds_are_refused() {
        assert!(held_out_block(9_999, 2, &[]).is_err());
        let e = held_out_block(10_000, 5, &[3, 10_003]).unwrap_err();
        assert!(e.contains("10003"), "{e}");
        assert_eq!(
            held_out_block(10_000, 3, &[1, 2]).unwrap(),
            vec![10_000, 10_001, 10_002]
        );
    }

    #[test]
    fn shards_partition_the_seeds() {
        let seeds: Vec<u64> = (0..7).collect();
        let parts: Vec<Vec<u64>> = (0..3).map(|i| shard(&seeds, i, 3)).collect();
        assert_eq!(parts.concat(), seeds);
        assert!(parts.iter().all(|p| p.len() == 2 || p.len() == 3));
    }
}
