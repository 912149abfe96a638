//! The held-out evaluation: shards, workers, sweeps and the training-seed guard.

use super::*;

#[test]
fn eval_runs_held_out_episodes_and_shards_merge_to_the_same_report() {
    let dir = scratch("eval");
    let ckpt = trained_run().join("run/ckpt_0002");
    let eval = |extra: &[&str], out: &str| {
        let out = dir.join(out);
        let mut args = vec![
            "eval",
            "--policy",
            ckpt.to_str().unwrap(),
            "--episodes",
            "2",
            "--max-steps",
            "12",
        ];
        args.extend_from_slice(extra);
        args.extend_from_slice(&["--out", out.to_str().unwrap()]);
        let o = run(&args);
        assert!(o.status.success(), "{}", text(&o));
        out
    };
    let full = eval(&[], "full");
    let want = episodes(&full);
    assert_eq!(want.len(), 2);
    for (e, seed) in want.iter().zip([10000, 10001]) {
        assert_eq!(e["seed"], seed);
        assert_eq!(e["steps"], 12, "a 2-epoch policy does not succeed: {e}");
        assert_eq!(e["success"], false);
        // Only the frames of the coming windows are rendered: steps 0 and 6–10 of 12.
        assert_eq!(e["renders"], 6, "{e}");
        for key in [
            "label",
            "min_tcp_to_goal",
            "first_grasp_step",
            "deciding_step",
        ] {
            assert!(e.get(key).is_some(), "{key} missing: {e}");
        }
    }
    let md = std::fs::read_to_string(full.join("report.md")).unwrap();
    assert!(
        md.contains("| run 1 |") && md.contains("0/2 = 0.0 %"),
        "{md}"
    );
    // Both failures are in the .rrd, each with its taxonomy label.
    let recs = recordings(&full.join("failures.rrd"));
    assert_eq!(recs.len(), 2);
    for store in &recs {
        let tax = rows::<rerun::components::Text>(
            store,
            "episode/taxonomy",
            rerun::TextLog::descriptor_text().component,
        );
        assert_eq!(tax.len(), 1, "{tax:?}");
        let label = tax[0].1[0].as_str().to_owned();
        assert!(
            ["Idle", "No-Grasp", "Drop", "Near-Miss", "Unknown"]
                .iter()
                .any(|l| label.starts_with(l)),
            "{label}"
        );
    }

    // Shards and merge give the unsharded report's rows; so do two workers.
    let s0 = eval(&["--shard", "0/2"], "s0");
    let s1 = eval(&["--shard", "1/2"], "s1");
    assert_eq!(episodes(&s0).len(), 1);
    let merged = dir.join("merged");
    let o = run(&[
        "merge",
        s0.to_str().unwrap(),
        s1.to_str().unwrap(),
        "--out",
        merged.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(episodes(&merged), want);
    assert_eq!(recordings(&merged.join("failures.rrd")).len(), 2);
    let o = run(&[
        "merge",
        s0.to_str().unwrap(),
        s0.to_str().unwrap(),
        "--out",
        merged.to_str().unwrap(),
    ]);
    assert!(!o.status.success(), "a shard merged twice must be refused");
    let o = run(&[
        "merge",
        s0.to_str().unwrap(),
        s1.to_str().unwrap(),
        "--out",
        s0.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success() && text(&o).contains("one of the shards"),
        "{}",
        text(&o)
    );
    assert_eq!(episodes(&s0).len(), 1, "the shard is untouched");
    // Workers run one thread each (the others two): MKL sums in another order, so the
    // kinematic metrics may differ in the last digits; everything else is exact.
    // With --counterfactual (passed on to the workers): the same results, and each failure's
    // recording holds the expert's answer at every prediction (steps 0 and 10 of 12).
    let workers = eval(&["--workers", "2", "--counterfactual"], "workers");
    same_rows(&episodes(&workers), &want);
    let recs = recordings(&workers.join("failures.rrd"));
    assert_eq!(recs.len(), 2);
    for store in &recs {
        let d = rows::<rerun::components::Scalar>(
            store,
            "counterfactual/divergence",
            rerun::Scalars::descriptor_scalars().component,
        );
        assert_eq!(d.iter().map(|r| r.0).collect::<Vec<_>>(), [0, 10]);
    }
    assert!(
        !entities(&recordings(&full.join("failures.rrd"))[0]).contains("counterfactual/divergence"),
        "only on request"
    );

    // kill -9 after the first episode: the rerun keeps it, runs only the second, and the
    // report is the uninterrupted one's; other settings are refused, --restart starts over.
    let resumed = dir.join("resumed");
    let mut child = bin()
        .args([
            "eval",
            "--policy",
            ckpt.to_str().unwrap(),
            "--episodes",
            "2",
        ])
        .args(["--max-steps", "12", "--out", resumed.to_str().unwrap()])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let jsonl = resumed.join("episodes.jsonl");
    let lines = || std::fs::read_to_string(&jsonl).map_or(0, |t| t.lines().count());
    while lines() == 0 {
        assert!(
            child.try_wait().unwrap().is_none(),
            "eval ended before it was killed"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert_eq!(lines(), 1);
    let again = |extra: &[&str]| {
        let mut args = vec![
            "eval",
            "--policy",
            ckpt.to_str().unwrap(),
            "--episodes",
            "2",
        ];
        args.extend_from_slice(extra);
        args.extend_from_slice(&["--out", resumed.to_str().unwrap()]);
        run(&args)
    };
    let o = again(&["--max-steps", "12"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("resuming: 1 episodes"), "{}", text(&o));
    assert_eq!(episodes(&resumed), want);
    assert_eq!(lines(), 2, "nothing duplicated");
    let failures = recordings(&resumed.join("failures.rrd")).len();
    assert!((1..=2).contains(&failures), "{failures} failures logged");
    let o = again(&["--max-steps", "13"]);
    assert!(!o.status.success());
    assert!(
        text(&o).contains("other settings") && text(&o).contains("--restart"),
        "{}",
        text(&o)
    );
    assert_eq!(episodes(&resumed), want, "a refused run changes nothing");
    let o = again(&["--max-steps", "12", "--restart"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(!text(&o).contains("resuming"), "{}", text(&o));
    assert_eq!(episodes(&resumed), want);
    assert_eq!(recordings(&resumed.join("failures.rrd")).len(), 2);
}

#[test]
fn eval_sweep_picks_a_checkpoint_and_runs_disjoint_stability_blocks() {
    let dir = scratch("eval-sweep");
    let run_dir = trained_run().join("run");
    let out = dir.join("sweep");
    let o = run(&[
        "eval",
        "--sweep",
        run_dir.to_str().unwrap(),
        "--sweep-episodes",
        "1",
        "--runs",
        "2",
        "--episodes",
        "1",
        "--max-steps",
        "10",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let rows = episodes(&out);
    let blocks: Vec<(String, u64)> = rows
        .iter()
        .map(|e| {
            (
                e["block"].as_str().unwrap().to_owned(),
                e["seed"].as_u64().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        blocks,
        [
            ("sweep".to_owned(), 10000),
            ("sweep".to_owned(), 10000),
            ("run 1".to_owned(), 10001),
            ("run 2".to_owned(), 10002)
        ]
    );
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    // Equal (zero) success rates: the later checkpoint wins the tie.
    assert!(
        r["best_checkpoint"]
            .as_str()
            .unwrap()
            .ends_with("ckpt_0002"),
        "{}",
        r["best_checkpoint"]
    );
    assert_eq!(r["stability"]["success_rates"].as_array().unwrap().len(), 2);
}

#[test]
fn eval_refuses_training_seeds() {
    let dir = scratch("eval-seeds");
    let trained = trained_run().join("run");
    // A run folder whose seeds.json claims a held-out seed was trained on.
    let fake = dir.join("run");
    std::fs::create_dir_all(fake.join("ckpt_0002")).unwrap();
    for f in ["model.safetensors", "config.json", "normalization.json"] {
        std::fs::copy(
            trained.join("ckpt_0002").join(f),
            fake.join("ckpt_0002").join(f),
        )
        .unwrap();
    }
    std::fs::copy(trained.join("run.json"), fake.join("run.json")).unwrap();
    std::fs::write(fake.join("seeds.json"), "[2, 10001]").unwrap();
    let ckpt = fake.join("ckpt_0002");
    let out = dir.join("out");
    for (first, want) in [
        ("10000", "seed 10001 was a training seed"),
        ("5", "evaluation seeds start at 10000"),
    ] {
        let o = run(&[
            "eval",
            "--policy",
            ckpt.to_str().unwrap(),
            "--episodes",
            "3",
            "--first-seed",
            first,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(1), "{}", text(&o));
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(want), "{err}");
        assert_eq!(err.lines().count(), 1, "one line: {err}");
        assert!(!out.exists(), "refused before writing anything");
    }
}
