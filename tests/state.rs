//! The `state` tokenizer end to end: its tokens against the simulator's poses on a replayed
//! demo, and demos → `features --encoder state` → train → `eval` with no camera rendered.

mod support;

use slotscope::sim::{EnvId, Sim, SimConfig};
use std::path::{Path, PathBuf};
use support::{run, scratch, text};

/// One short PickCube demo (seed 2, 50 steps) and its state features, made once.
fn state_features() -> &'static (PathBuf, PathBuf) {
    static DIRS: std::sync::OnceLock<(PathBuf, PathBuf)> = std::sync::OnceLock::new();
    DIRS.get_or_init(|| {
        let dir = scratch("state-features");
        let (demos, feats) = (dir.join("demos"), dir.join("features"));
        support::short_demo(&demos);
        let o = run(&[
            "features",
            "--demos",
            demos.to_str().unwrap(),
            "--encoder",
            "state",
            "--out",
            feats.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", text(&o));
        (demos, feats)
    })
}

fn close(a: &[f32], b: &[f32], what: &str, step: usize) {
    let d = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(d < 1e-4, "{what} at step {step}: {a:?} vs {b:?}");
}

#[test]
fn state_tokens_equal_the_simulators_poses_on_a_replayed_demo() {
    let (demos, feats) = state_features();
    let shard = candle_core::safetensors::load(
        feats.join("demo_00002.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let tokens = shard["tokens"].to_vec3::<f32>().unwrap();
    let actions = shard["actions"].to_vec2::<f32>().unwrap();
    assert_eq!(shard["tokens"].dims(), &[actions.len(), 3, 7]);
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(feats.join("features.json")).unwrap())
            .unwrap();
    assert_eq!(manifest["encoder"], "state");
    // Replay the demo's actions live, unrendered, and read the poses off each observation.
    let mut sim = Sim::new(SimConfig::new(EnvId::PickCube)).unwrap();
    sim.set_render(false).unwrap();
    let renders = sim.renders().unwrap();
    let mut obs = sim.reset(2).unwrap();
    assert!(obs.cameras.iter().all(|c| !c.is_rendered()));
    for (t, a) in actions.iter().enumerate() {
        let cube = &obs.objects[0];
        let tcp = obs.tcp;
        // Order: cube pose, goal position (zero-padded), TCP pose; world frame, metres.
        close(&tokens[t][0][..3], &cube.p, "token 0 = cube position", t);
        close(&tokens[t][0][3..], &cube.q, "token 0 = cube quaternion", t);
        close(&tokens[t][1][..3], &obs.goal, "token 1 = goal position", t);
        assert_eq!(tokens[t][1][3..], [0.0; 4]);
        close(&tokens[t][2][..3], &tcp.p, "token 2 = TCP position", t);
        close(&tokens[t][2][3..], &tcp.q, "token 2 = TCP quaternion", t);
        obs = sim.step(&std::array::from_fn(|i| a[i])).unwrap();
    }
    assert!(obs.success, "the demo replays to success");
    // The world frame: the 4 cm cube starts resting on the table (z = 0.02 m).
    assert!(
        (tokens[0][0][2] - 0.02).abs() < 2e-3,
        "cube z {}",
        tokens[0][0][2]
    );
    assert_eq!(sim.renders().unwrap(), renders, "nothing was rendered");
    // The 2D goal inputs came from the camera models alone.
    let exact = shard["goal_2d_exact"].to_vec2::<f32>().unwrap();
    assert!(
        exact[0].iter().all(|v| (0.05..0.95).contains(v)),
        "{:?}",
        exact[0]
    );
    let _ = demos;
}

fn report(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap()
}

#[test]
fn a_state_token_policy_trains_and_evaluates_without_rendering() {
    let (_, feats) = state_features();
    let dir = scratch("state-policy");
    let run_dir = dir.join("run");
    support::train_tiny(feats, &run_dir, &["--goal", "none"]);
    // The state tokens are Z-scored per token and component, with the checkpoint.
    let norm: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("ckpt_0002/normalization.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(norm["visual"]["mean"].as_array().unwrap().len(), 21);
    let eval = dir.join("eval");
    let o = run(&[
        "eval",
        "--policy",
        run_dir.join("ckpt_0002").to_str().unwrap(),
        "--episodes",
        "2",
        "--max-steps",
        "30",
        "--out",
        eval.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let r = report(&eval);
    let block = &r["blocks"][0];
    let episodes = block["episodes"].as_array().unwrap();
    assert_eq!(episodes.len(), 2);
    for e in episodes {
        assert!(e["steps"].as_u64().unwrap() > 0);
        assert_eq!(
            e["renders"], 0,
            "a state-token episode renders no camera: {e}"
        );
    }
    assert!(block["summary"]["steps_per_s"].as_f64().unwrap() > 0.0);
    assert!(block["summary"]["episodes_per_min"].as_f64().unwrap() > 0.0);
}

/// The bundled state-token policy (assets/models/pickcube-state-policy) closed loop on
/// held-out seeds, as `record --policy …state…` runs it: it succeeds, and renders nothing.
#[test]
fn the_bundled_state_policy_succeeds_without_rendering() {
    let dir = scratch("bundled-state");
    let ckpt = slotscope::assets::path("assets/models/pickcube-state-policy/ckpt");
    let o = run(&[
        "eval",
        "--policy",
        ckpt.to_str().unwrap(),
        "--episodes",
        "6",
        "--first-seed",
        "10000",
        "--workers",
        "2",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let r = report(&dir);
    let summary = &r["blocks"][0]["summary"];
    assert!(summary["successes"].as_u64().unwrap() >= 5, "{summary}");
    assert_eq!(summary["renders"], 0, "{summary}");
}
