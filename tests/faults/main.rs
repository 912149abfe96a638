//! Crash tests: every long job killed with SIGKILL at its worst instants
//! (`SLOTSCOPE_FAULT=POINT@N`, see `app/src/fault.rs`) and run again must keep what was
//! finished, redo what was not, and end with what an uninterrupted run writes — nothing lost,
//! nothing duplicated, no temporary left behind.

#[path = "../support/mod.rs"]
mod support;

use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::Output;
use support::*;

/// Runs the binary with a fault armed; it must die of SIGKILL there.
fn killed_at(point: &str, args: &[&str]) -> Output {
    let o = bin()
        .env("SLOTSCOPE_FAULT", point)
        .args(args)
        .output()
        .unwrap();
    assert_eq!(
        o.status.signal(),
        Some(libc::SIGKILL),
        "not killed at {point}: {}",
        text(&o)
    );
    o
}

fn ok(args: &[&str]) -> Output {
    let o = run(args);
    assert!(o.status.success(), "{}", text(&o));
    o
}

/// Files a killed run may leave and the next must clear: `.NAME.partial-PID`.
fn partials(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".partial-") || n.contains(".old-"))
        .collect()
}

/// `train` of a tiny policy on the shared state-token features into `out`, with `extra`.
fn train_args(out: &Path, extra: &[&str]) -> Vec<String> {
    let feats = state_run().join("features");
    let head = [
        "train",
        "--features",
        s(&feats),
        "--config",
        "tiny",
        "--out",
        s(out),
    ];
    head.iter().chain(extra).map(|a| a.to_string()).collect()
}

/// A resumed run (`cut`) ends where the uninterrupted one (`whole`) does: its last checkpoint's
/// weights and optimizer state and its `loss.csv`, byte for byte.
fn same_run_files(cut: &Path, whole: &Path, ckpt: &str) {
    for f in [
        format!("{ckpt}/model.safetensors"),
        format!("{ckpt}/optimizer.safetensors"),
        "loss.csv".to_owned(),
    ] {
        assert!(
            std::fs::read(cut.join(&f)).unwrap() == std::fs::read(whole.join(&f)).unwrap(),
            "{f}: the resumed run differs from the uninterrupted one"
        );
    }
}

/// A run folder's `snapshot_*` folders, sorted.
fn snapshot_dirs(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("snapshot_"))
        .collect();
    v.sort();
    v
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Two PickCube demos (seeds 2 and 3), their state-token features, a tiny policy: made once.
fn state_run() -> &'static Path {
    static DIR: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let dir = scratch("faults-state-run");
        let (demos, feats) = (dir.join("demos"), dir.join("features"));
        ok(&[
            "demos",
            "--count",
            "2",
            "--seeds",
            "2..40",
            "--out",
            s(&demos),
        ]);
        ok(&[
            "features",
            "--demos",
            s(&demos),
            "--encoder",
            "state",
            "--out",
            s(&feats),
        ]);
        train_tiny(&feats, &dir.join("run"), &[]);
        dir
    })
}

/// Every (seed) of a demos folder's part files, in file order.
fn demo_seeds(dir: &Path) -> Vec<u64> {
    let mut parts: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            let n = p.file_name().unwrap().to_string_lossy();
            n.starts_with("part-") && n.ends_with(".json")
        })
        .collect();
    parts.sort();
    parts
        .iter()
        .flat_map(|p| {
            let j: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap();
            j["episodes"]
                .as_array()
                .unwrap()
                .iter()
                .map(|e| e["episode_seed"].as_u64().unwrap())
                .collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn demos_killed_between_a_demo_and_its_mark_keep_it_once() {
    let dir = scratch("faults-demos");
    let out = dir.join("demos");
    let args = [
        "demos",
        "--count",
        "2",
        "--seeds",
        "2..40",
        "--out",
        s(&out),
    ];
    // The second seed's trajectory is in the part file, attempted.json does not list it yet.
    killed_at("demos:before-marker@2", &args);
    let o = ok(&args);
    assert!(
        text(&o).contains("written but not yet marked") && text(&o).contains("2/2"),
        "{}",
        text(&o)
    );
    assert_eq!(
        demo_seeds(&out),
        demo_seeds(&state_run().join("demos")),
        "the seeds of an uninterrupted run, each once"
    );
    // A third run has nothing to do.
    let o = ok(&args);
    assert!(text(&o).contains("2/2"), "{}", text(&o));
    assert_eq!(demo_seeds(&out).len(), 2);
}

#[test]
fn features_killed_before_a_shard_is_renamed_redo_only_that_shard() {
    let dir = scratch("faults-features");
    let want = state_run().join("features");
    let out = dir.join("features");
    let args = [
        "features",
        "--demos",
        state_run().join("demos").to_str().unwrap(),
        "--encoder",
        "state",
        "--out",
        s(&out),
    ]
    .map(String::from);
    let args: Vec<&str> = args.iter().map(|a| a.as_str()).collect();
    // source.json and the first shard are saved, the second shard written under its
    // temporary name only.
    killed_at("files:before-rename@3", &args);
    assert_eq!(partials(&out).len(), 1, "{:?}", partials(&out));
    let o = ok(&args);
    assert!(text(&o).contains("│ 2     ┆ 1       ┆ 1"), "{}", text(&o));
    assert!(partials(&out).is_empty(), "{:?}", partials(&out));
    for name in ["demo_00002.safetensors", "demo_00003.safetensors"] {
        assert!(
            std::fs::read(out.join(name)).unwrap() == std::fs::read(want.join(name)).unwrap(),
            "{name} differs from an uninterrupted run's"
        );
    }
}

#[test]
fn frames_killed_before_a_shard_is_renamed_render_it_again() {
    let dir = scratch("faults-frames");
    let demos = dir.join("demos");
    short_demo(&demos);
    let out = dir.join("frames");
    let args = ["frames", "--demos", s(&demos), "--out", s(&out)];
    killed_at("files:before-rename@1", &args);
    assert!(!out.join("demo_00002.safetensors").exists());
    assert_eq!(partials(&out).len(), 1, "{:?}", partials(&out));
    let o = ok(&args);
    assert!(text(&o).contains("│ 1     ┆ 1       ┆ 0"), "{}", text(&o));
    assert!(partials(&out).is_empty(), "{:?}", partials(&out));
    let t = candle_core::safetensors::load(
        out.join("demo_00002.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    assert_eq!(t["rgb"].dim(0).unwrap(), 50, "every step of the demo");
}

#[test]
fn train_killed_inside_a_checkpoint_save_resumes_to_the_same_weights() {
    let dir = scratch("faults-train");
    let args = |out: &Path| {
        train_args(
            out,
            &[
                "--epochs",
                "3",
                "--save-every",
                "1",
                "--batch-size",
                "16",
                "--dropout",
                "0",
            ],
        )
    };
    let (whole, cut) = (dir.join("whole"), dir.join("cut"));
    ok(&args(&whole).iter().map(|a| a.as_str()).collect::<Vec<_>>());
    let cut_args = args(&cut);
    let cut_args: Vec<&str> = cut_args.iter().map(|a| a.as_str()).collect();
    // Epoch 2's weights are saved, its optimizer state and trainer.json not yet.
    killed_at("train:checkpoint-half-saved@2", &cut_args);
    assert!(cut.join("ckpt_0001/trainer.json").is_file());
    assert!(
        !cut.join("ckpt_0002").exists(),
        "a half-saved checkpoint is visible"
    );
    let mut resume = cut_args.clone();
    resume.push("--resume");
    let o = ok(&resume);
    assert!(text(&o).contains("resuming"), "{}", text(&o));
    assert!(partials(&cut).is_empty(), "{:?}", partials(&cut));
    // Without dropout training is deterministic: the resumed run is the uninterrupted one.
    for f in ["model.safetensors", "optimizer.safetensors"] {
        assert!(
            std::fs::read(cut.join("ckpt_0003").join(f)).unwrap()
                == std::fs::read(whole.join("ckpt_0003").join(f)).unwrap(),
            "{f}: the resumed run differs from the uninterrupted one"
        );
    }
}

/// A kill mid-epoch loses at most the batches since the last snapshot: the resumed run
/// continues at the snapshot's batch, with dropout, and ends where an unbroken run does.
#[test]
fn train_killed_mid_epoch_resumes_from_its_snapshot_to_the_same_weights() {
    let dir = scratch("faults-train-snapshot");
    let args = |out: &Path| {
        // A snapshot after every batch.
        let snapshots = ["--snapshot-minutes", "1e-9"];
        let budget = ["--epochs", "2", "--save-every", "2", "--batch-size", "8"];
        train_args(out, &[&budget[..], &snapshots[..]].concat())
    };
    let (whole, cut) = (dir.join("whole"), dir.join("cut"));
    ok(&args(&whole).iter().map(|a| a.as_str()).collect::<Vec<_>>());
    assert!(
        snapshot_dirs(&whole).is_empty(),
        "the last checkpoint leaves snapshots behind: {:?}",
        snapshot_dirs(&whole)
    );
    let cut_args = args(&cut);
    let cut_args: Vec<&str> = cut_args.iter().map(|a| a.as_str()).collect();
    // Killed after the third snapshot was written, before the second was removed.
    killed_at("train:snapshot-saved@3", &cut_args);
    assert!(!cut.join("ckpt_0002").exists());
    assert_eq!(
        snapshot_dirs(&cut),
        ["snapshot_000000002", "snapshot_000000003"]
    );
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(cut.join("snapshot_000000003/trainer.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        (state["epoch"].as_u64(), state["step"].as_u64()),
        (Some(0), Some(3))
    );
    let o = run(&cut_args);
    assert!(
        !o.status.success() && text(&o).contains("pass --resume"),
        "a snapshot without --resume: {}",
        text(&o)
    );
    let mut resume = cut_args.clone();
    resume.push("--resume");
    let o = ok(&resume);
    assert!(text(&o).contains("at epoch 1, batch 4"), "{}", text(&o));
    assert!(partials(&cut).is_empty(), "{:?}", partials(&cut));
    assert!(snapshot_dirs(&cut).is_empty(), "{:?}", snapshot_dirs(&cut));
    same_run_files(&cut, &whole, "ckpt_0002");
}

/// `bash scripts/carry.sh WHAT STUDY arm`, carrying through `carry` (not assets/carry/).
fn carry_sh(what: &str, study: &Path, carry: &Path) -> Output {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/carry.sh");
    std::process::Command::new("bash")
        .arg(&script)
        .args([what, s(study), "arm"])
        .env("SLOTSCOPE_CARRY", carry)
        .output()
        .unwrap()
}

/// A machine replaced mid-run: `scripts/carry.sh save` keeps the arm's finished checkpoint and
/// newest snapshot (not the older one a kill left), the folder goes, `restore` puts them back,
/// and `--resume` ends where an unbroken run does.
#[test]
fn train_carried_to_a_new_machine_resumes_to_the_same_weights() {
    let dir = scratch("faults-train-carry");
    let args = |out: &Path| {
        let budget = ["--epochs", "2", "--save-every", "1", "--batch-size", "8"];
        train_args(
            out,
            &[&budget[..], &["--snapshot-minutes", "1e-9"][..]].concat(),
        )
    };
    let whole = dir.join("whole");
    ok(&args(&whole).iter().map(|a| a.as_str()).collect::<Vec<_>>());
    // The batches of an epoch: the optimizer steps at the first checkpoint.
    let first: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(whole.join("ckpt_0001/trainer.json")).unwrap(),
    )
    .unwrap();
    let batches = first["optimizer_steps"].as_u64().unwrap();
    let study = dir.join("study");
    let cut = study.join("arms/arm/run");
    let owned = args(&cut);
    let mut cut_args: Vec<&str> = owned.iter().map(|a| a.as_str()).collect();
    // Past the first epoch's checkpoint, three batches into the second.
    let at = batches + 3;
    killed_at(&format!("train:snapshot-saved@{at}"), &cut_args);
    assert!(cut.join("ckpt_0001/trainer.json").is_file());
    assert!(!cut.join("ckpt_0002").exists());
    assert_eq!(snapshot_dirs(&cut).len(), 2, "{:?}", snapshot_dirs(&cut));
    let newest = snapshot_dirs(&cut).pop().unwrap();
    let carry = dir.join("carry");
    let carry_sh = |what: &str| carry_sh(what, &study, &carry);
    // The study's record of its plan travels too (a `trained_in` plan checks it).
    std::fs::write(study.join("plan.toml"), "name = \"the study\"\n").unwrap();
    let o = carry_sh("save");
    assert!(o.status.success(), "{}", text(&o));
    let kept = carry.join("study/arm/run");
    assert_eq!(snapshot_dirs(&kept), [newest.clone()]);
    assert!(kept.join("ckpt_0001/model.safetensors").is_file());
    // The machine goes with its runs; a restore over a run that is there is refused.
    let o = carry_sh("restore");
    assert!(
        !o.status.success() && text(&o).contains("already exists"),
        "{}",
        text(&o)
    );
    std::fs::remove_dir_all(&study).unwrap();
    let o = carry_sh("restore");
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(snapshot_dirs(&cut), [newest]);
    assert_eq!(
        std::fs::read_to_string(study.join("plan.toml")).unwrap(),
        "name = \"the study\"\n"
    );
    cut_args.push("--resume");
    let o = ok(&cut_args);
    assert!(text(&o).contains("resuming"), "{}", text(&o));
    same_run_files(&cut, &whole, "ckpt_0002");
}

/// Ctrl-C or SIGTERM (a stopped study, `timeout`, a scheduler) loses nothing: `train` saves a
/// snapshot at the batch it reached, exits 130, and `--resume` ends where an unbroken run does.
#[test]
fn train_stopped_by_sigterm_saves_where_it_stopped_and_resumes_to_the_same_weights() {
    let dir = scratch("faults-train-sigterm");
    let args = |out: &Path| {
        // No timed snapshots: what the stop leaves is the stop's own.
        let budget = ["--epochs", "15", "--save-every", "15", "--batch-size", "8"];
        train_args(
            out,
            &[&budget[..], &["--snapshot-minutes", "600"][..]].concat(),
        )
    };
    let (whole, cut) = (dir.join("whole"), dir.join("cut"));
    ok(&args(&whole).iter().map(|a| a.as_str()).collect::<Vec<_>>());
    let owned = args(&cut);
    let mut cut_args: Vec<&str> = owned.iter().map(|a| a.as_str()).collect();
    let (status, seen) = sigterm_after(&cut_args, "epoch 1/15");
    assert_eq!(status.code(), Some(130), "{seen}");
    assert!(
        seen.contains("interrupted: saved where it stopped"),
        "{seen}"
    );
    assert!(!cut.join("ckpt_0015").exists(), "{seen}");
    assert_eq!(snapshot_dirs(&cut).len(), 1, "{seen}");
    cut_args.push("--resume");
    let o = ok(&cut_args);
    assert!(text(&o).contains("resuming"), "{}", text(&o));
    assert!(snapshot_dirs(&cut).is_empty(), "{:?}", snapshot_dirs(&cut));
    same_run_files(&cut, &whole, "ckpt_0015");
}

/// An eval folder's episodes: each of `seeds` once in the report and in the trajectories.
fn reported_and_kept_once(out: &Path, seeds: &[u64]) {
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let mut reported: Vec<u64> = r["blocks"][0]["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["seed"].as_u64().unwrap())
        .collect();
    reported.sort();
    assert_eq!(reported, seeds, "each episode once");
    let traj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("episodes.json")).unwrap()).unwrap();
    let mut kept: Vec<u64> = traj["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["episode_seed"].as_u64().unwrap())
        .collect();
    kept.sort();
    assert_eq!(kept, seeds, "each trajectory once");
}

/// An eval folder of failed episodes: each of `seeds` once in the report, in failures.rrd
/// and in the trajectories.
fn each_episode_once(out: &Path, seeds: &[u64]) {
    reported_and_kept_once(out, seeds);
    assert_eq!(
        recordings(&out.join("failures.rrd")).len(),
        seeds.len(),
        "each failed episode recorded once"
    );
}

/// `eval` of the state run's checkpoint `ckpt` on 3 episodes of 12 steps (all fail) into `out`.
fn three_episodes<'a>(ckpt: &'a Path, out: &'a Path) -> [&'a str; 9] {
    [
        "eval",
        "--policy",
        s(ckpt),
        "--episodes",
        "3",
        "--max-steps",
        "12",
        "--out",
        s(out),
    ]
}

#[test]
fn eval_killed_between_recording_and_marking_an_episode_keeps_each_once() {
    let dir = scratch("faults-eval");
    let ckpt = state_run().join("run/ckpt_0002");
    let out = dir.join("eval");
    let args = three_episodes(&ckpt, &out);
    // The second episode is in failures.rrd and episodes.h5, not yet in episodes.jsonl.
    killed_at("eval:episode-recorded@2", &args);
    // The resumed run is killed the same way: it has finished one episode (its trajectory
    // in its own file beside the earlier ones) and recorded the next.
    let o = killed_at("eval:episode-recorded@2", &args);
    assert!(text(&o).contains("resuming: 1 episodes"), "{}", text(&o));
    let o = ok(&args);
    assert!(text(&o).contains("resuming: 2 episodes"), "{}", text(&o));
    each_episode_once(&out, &[10000, 10001, 10002]);
    // Once more, all done: the killed tries' recordings (still beside the files) stay out.
    let o = ok(&args);
    assert!(text(&o).contains("resuming: 3 episodes"), "{}", text(&o));
    assert_eq!(recordings(&out.join("failures.rrd")).len(), 3);

    // Trajectory files torn as a kill inside an HDF5 write leaves them (each copy, the
    // merged one and those kept aside): the episodes are not kept without their
    // trajectories, they run again.
    fn tear(dir: &Path) {
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                tear(&p);
            } else if p.extension().is_some_and(|x| x == "h5") {
                let f = std::fs::File::options().write(true).open(&p).unwrap();
                f.set_len(96).unwrap();
            }
        }
    }
    tear(&out);
    let o = ok(&args);
    assert!(
        text(&o).contains("3 finished episode(s)") && text(&o).contains("run again"),
        "{}",
        text(&o)
    );
    each_episode_once(&out, &[10000, 10001, 10002]);
}

/// A machine replaced mid-evaluation: `scripts/carry.sh save` keeps the arm's finished
/// episodes and their trajectories (not failures.rrd: camera frames), `restore` on the next
/// machine puts them back, and `eval` runs only the rest — each episode once in the report and
/// the trajectories, and the new failures' recordings once.
#[test]
fn eval_carried_to_a_new_machine_runs_only_the_rest() {
    fn copy_dir(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap().flatten() {
            if e.path().is_dir() {
                copy_dir(&e.path(), &to.join(e.file_name()));
            } else {
                std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
            }
        }
    }
    let dir = scratch("faults-eval-carry");
    let study = dir.join("study");
    let run = study.join("arms/arm/run");
    copy_dir(&state_run().join("run"), &run);
    let ckpt = run.join("ckpt_0002");
    let out = study.join("arms/arm/eval");
    let args = three_episodes(&ckpt, &out);
    // One episode finished, the second recorded but not marked: the machine goes.
    killed_at("eval:episode-recorded@2", &args);
    let carry = dir.join("carry");
    let carry_sh = |what: &str| carry_sh(what, &study, &carry);
    let o = carry_sh("save");
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("1 finished episode line"), "{}", text(&o));
    let kept = carry.join("study/arm/eval");
    assert!(kept.join("episodes.jsonl").is_file());
    fn files(dir: &Path, found: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            if e.path().is_dir() {
                files(&e.path(), found);
            } else {
                found.push(e.path());
            }
        }
    }
    let mut carried = Vec::new();
    files(&kept, &mut carried);
    assert!(
        carried
            .iter()
            .all(|f| f.extension().is_none_or(|x| x != "rrd")),
        "recordings carried: {carried:?}"
    );
    assert!(carried
        .iter()
        .any(|f| f.extension().is_some_and(|x| x == "h5")));
    std::fs::remove_dir_all(&study).unwrap();
    let o = carry_sh("restore");
    assert!(o.status.success(), "{}", text(&o));
    let o = ok(&args);
    assert!(text(&o).contains("resuming: 1 episodes"), "{}", text(&o));
    reported_and_kept_once(&out, &[10000, 10001, 10002]);
    // The two episodes run here failed and are recorded; the carried one is not.
    assert_eq!(recordings(&out.join("failures.rrd")).len(), 2);
}

#[test]
fn eval_killed_while_its_workers_run_keeps_their_episodes_and_takes_them_down() {
    let dir = scratch("faults-eval-workers");
    let ckpt = state_run().join("run/ckpt_0002");
    let out = dir.join("eval");
    let mut args = vec![
        "eval",
        "--policy",
        s(&ckpt),
        "--episodes",
        "4",
        "--max-steps",
        "12",
        "--workers",
        "2",
        "--out",
        s(&out),
    ];
    // The parent dies once a worker has finished an episode; the workers die with it.
    killed_at("eval:workers-progress@1", &args);
    let plan = format!("{}", out.join("plan-0.json").display());
    let workers = out.join("workers");
    let orphans = || processes_naming(&plan) + processes_holding(&workers);
    let t = std::time::Instant::now();
    while orphans() > 0 && t.elapsed().as_secs() < 30 {
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    assert_eq!(orphans(), 0, "the workers outlived their killed parent");
    // A dying worker's HDF5 lock (flock) goes with its last file, which the kernel may close
    // after /proc stops listing its files: wait for the locks themselves.
    for e in std::fs::read_dir(&workers).unwrap().flatten() {
        let h5 = e.path().join("episodes.h5");
        let free = || std::fs::File::open(&h5).map_or(true, |f| f.try_lock().is_ok());
        while !free() && t.elapsed().as_secs() < 60 {
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        assert!(free(), "{} is still locked", h5.display());
    }
    let finished: usize = std::fs::read_dir(out.join("workers"))
        .unwrap()
        .flatten()
        .filter_map(|e| std::fs::read_to_string(e.path().join("episodes.jsonl")).ok())
        .map(|t| {
            // A line torn by the kill is not an episode.
            t.lines()
                .filter(|l| serde_json::from_str::<serde_json::Value>(l).is_ok())
                .count()
        })
        .sum();
    assert!(finished >= 1, "a worker had finished an episode");

    let o = ok(&args);
    let resumed = format!("resuming: {finished} episodes");
    assert!(
        text(&o).contains(&resumed),
        "want {resumed:?}: {}",
        text(&o)
    );
    each_episode_once(&out, &[10000, 10001, 10002, 10003]);

    // Run again with everything done: no worker has an episode to run, and it is all kept.
    let o = ok(&args);
    assert!(text(&o).contains("resuming: 4 episodes"), "{}", text(&o));
    assert_eq!(recordings(&out.join("failures.rrd")).len(), 4);

    // --restart starts over: nothing the earlier runs left is joined by a later resume.
    args[8] = "1"; // --workers
    args.push("--restart");
    let o = ok(&args);
    assert!(!text(&o).contains("resuming"), "{}", text(&o));
    let left: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("earlier-") || n == "workers" || n.starts_with("plan-"))
        .collect();
    assert!(left.is_empty(), "--restart left {left:?}");
    assert_eq!(recordings(&out.join("failures.rrd")).len(), 4);
}

#[test]
fn eval_refuses_an_out_another_run_holds() {
    // A second eval in the folder of a live one (a study restarted while the first runs)
    // would take its open files for torn ones and move its workers' folders.
    let dir = scratch("faults-eval-locked");
    let out = dir.join("eval");
    std::fs::create_dir_all(&out).unwrap();
    let held = std::fs::File::create(out.join(".slotscope.lock")).unwrap();
    held.try_lock().unwrap();
    std::fs::write(out.join("episodes.jsonl"), "kept as it is\n").unwrap();
    let ckpt = state_run().join("run/ckpt_0002");
    let o = run(&[
        "eval",
        "--policy",
        s(&ckpt),
        "--episodes",
        "1",
        "--max-steps",
        "5",
        "--out",
        s(&out),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        text(&o).contains("is in use by another slotscope run"),
        "{}",
        text(&o)
    );
    assert_eq!(
        std::fs::read_to_string(out.join("episodes.jsonl")).unwrap(),
        "kept as it is\n"
    );
    drop(held);
}
