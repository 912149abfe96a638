//! `replay`: recorded and ManiSkill episodes re-simulated exactly.

use super::*;

#[test]
fn replay_reproduces_recorded_and_maniskill_episodes_exactly() {
    let dir = scratch("replay");
    let rec = dir.join("rec.rrd");
    let o = run(&[
        "record",
        "--policy",
        "expert",
        "--no-encoder",
        "--episodes",
        "1",
        "--max-steps",
        "12",
        "--out",
        rec.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let h5 = dir.join("rec.h5");
    assert!(
        h5.is_file() && dir.join("rec.json").is_file(),
        "record writes the trajectory"
    );
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("rec.json")).unwrap()).unwrap();
    assert_eq!(meta["env_info"]["env_id"], "PickCube-v1");
    assert_eq!(meta["episodes"][0]["episode_seed"], 10000);
    let label = meta["episodes"][0]["slotscope"]["label"]
        .as_str()
        .unwrap()
        .to_owned();
    assert!(
        ["Idle", "No-Grasp"].contains(&label.as_str()),
        "12 planner steps never grasp: {label}"
    );

    let weights = encoder_weights().join("checkpoint.pt.tar");
    let out = dir.join("replay.rrd");
    let o = run(&[
        "replay",
        h5.to_str().unwrap(),
        "--failed-only",
        "--encoder",
        "spot",
        "--weights",
        weights.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(
        table.contains("states identical to the recording at all 13 steps"),
        "{table}"
    );
    let recs = recordings(&out);
    assert_eq!(recs.len(), 1);
    let have = entities(&recs[0]);
    for e in LAYOUT.iter().copied().chain([
        "episode/events",
        "episode/taxonomy",
        "world/cameras/base/slots",
        "world/cameras/base/goal_approx",
        "world/cameras/base/goal_marker",
        "episode/goal_error_px/base",
        "slots/side/binding",
        "slots/side/patch_counts",
    ]) {
        assert!(have.contains(e), "missing {e}; have {have:?}");
    }
    // The goal projects onto the marker's centroid (the sphere is fully visible at step 0).
    let err = rows::<rerun::components::Scalar>(
        &recs[0],
        "episode/goal_error_px/base",
        rerun::Scalars::descriptor_scalars().component,
    );
    assert!(err[0].1[0].0 .0 < 3.0, "goal error {} px", err[0].1[0].0 .0);
    let events = rows::<rerun::components::Text>(
        &recs[0],
        "episode/events",
        rerun::TextLog::descriptor_text().component,
    );
    let texts: Vec<&str> = events.iter().map(|(_, t)| t[0].as_str()).collect();
    assert!(
        texts
            .iter()
            .any(|t| t.starts_with("replay: states identical")),
        "{texts:?}"
    );
    assert!(
        texts.iter().any(|t| t.starts_with("closest approach")),
        "{texts:?}"
    );

    // ManiSkill's own demo files (here `slotscope demos` output, written by RecordEpisode).
    let demo = trained_run().join("demos/part-00002.h5");
    let o = run(&[
        "replay",
        demo.to_str().unwrap(),
        "--out",
        dir.join("demo.rrd").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(
        table.contains("success after 50 steps; states identical to the recording at all 51 steps"),
        "{table}"
    );

    // A filter that matches nothing: one line with the count.
    let o = run(&[
        "replay",
        h5.to_str().unwrap(),
        "--label",
        "drop",
        "--out",
        dir.join("x.rrd").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("no episode of") && err.contains("it has 1"),
        "{err}"
    );
}

#[test]
fn a_replayed_demo_agrees_with_its_expert_and_the_replay_is_unchanged() {
    let dir = scratch("replay-counterfactual");
    let demo = trained_run().join("demos/part-00002.h5");
    let out = dir.join("cf.rrd");
    let o = run(&[
        "replay",
        demo.to_str().unwrap(),
        "--counterfactual",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(
        table.contains("states identical to the recording at all 51 steps"),
        "the counterfactual changed the replay: {table}"
    );
    let rec = recordings(&out).remove(0);
    let have = entities(&rec);
    for e in [
        "counterfactual/divergence",
        "counterfactual/expert/j1",
        "world/counterfactual/expert_tcp",
        "world/chunk_tcp",
        "world/cameras/base/chunk",
    ] {
        assert!(have.contains(e), "missing {e}: {have:?}");
    }
    // Every H = 10 steps; from the demo's own start the planner plans the demo itself.
    let d: Vec<(i64, f64)> = rows::<rerun::components::Scalar>(
        &rec,
        "counterfactual/divergence",
        rerun::Scalars::descriptor_scalars().component,
    )
    .into_iter()
    .map(|(t, v)| (t, v[0].0 .0))
    .collect();
    assert_eq!(
        d.iter().map(|r| r.0).collect::<Vec<_>>(),
        [0, 10, 20, 30, 40],
        "{d:?}"
    );
    assert!(
        d[0].1 < 1e-4,
        "the expert disagrees with its own demo: {d:?}"
    );
    // The chunk's forward-kinematics path ends where the replayed TCP is 10 steps later
    // (joint-position control tracks its targets closely off contact): within 2 cm.
    let chunk = rows::<rerun::components::LineStrip3D>(
        &rec,
        "world/chunk_tcp",
        rerun::LineStrips3D::descriptor_strips().component,
    );
    let tcp = rows::<rerun::components::Position3D>(
        &rec,
        "world/tcp",
        rerun::Points3D::descriptor_positions().component,
    );
    let (_, strips) = &chunk[0];
    let end = *strips[0].0.last().unwrap();
    let at10 = tcp.iter().find(|(t, _)| *t == 10).expect("TCP at step 10");
    let reached = at10.1.last().unwrap().0;
    let gap = (0..3)
        .map(|i| (end.0[i] - reached.0[i]).powi(2))
        .sum::<f32>()
        .sqrt();
    assert!(gap < 0.02, "chunk path ends {gap} m from the reached TCP");
}
