//! End-to-end: the built `slotscope` binary against real ManiSkill episodes, with the
//! `.rrd` files read back through Rerun's own `ChunkStore` and the `rerun` CLI.

mod support;

use rerun::components::{AnnotationContext, ImageBuffer, ImageFormat, Position2D, TextLogLevel};
use slotscope::sim::{plan_expert, EnvId, Sim, SimConfig};
use slotscope_core::mask_stats;
use support::*;

const LAYOUT: &[&str] = &[
    "world",
    "world/cameras/base",
    "world/cameras/side",
    "world/cameras/base/rgb",
    "world/cameras/side/rgb",
    "world/cameras/base/segmentation",
    "world/cameras/side/segmentation",
    "world/cameras/base/goal",
    "world/cameras/side/goal",
    "world/goal",
    "world/tcp",
    "robot/qpos/j1",
    "robot/qpos/j7",
    "robot/qpos/gripper",
    "policy/action/j1",
    "policy/action/gripper",
    "episode/tcp_to_goal",
    "episode/is_grasped",
    "episode/outcome",
];

#[test]
fn record_logs_the_layout_and_the_projected_goal_lands_on_the_marker() {
    let dir = scratch("record");
    let out = dir.join("one.rrd");
    let o = run(&[
        "record",
        "--episodes",
        "1",
        "--seed",
        "10000",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    for col in [
        "episodes",
        "successes",
        "steps",
        "wall time",
        "steps/s",
        "1/1",
    ] {
        assert!(stdout.contains(col), "summary lacks {col:?}:\n{stdout}");
    }

    // The rerun CLI accepts the file, footer included.
    let verify = std::process::Command::new(rerun_cli())
        .args(["rrd", "verify"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        verify.status.success(),
        "rerun rrd verify: {}",
        text(&verify)
    );

    let recs = recordings(&out);
    assert_eq!(recs.len(), 1, "one recording per episode");
    let store = &recs[0];
    let have = entities(store);
    for e in LAYOUT {
        assert!(have.contains(*e), "missing entity {e}; have {have:?}");
    }

    let outcome = rows::<rerun::components::Text>(
        store,
        "episode/outcome",
        rerun::TextLog::descriptor_text().component,
    );
    assert!(
        outcome
            .iter()
            .any(|(_, t)| t[0].as_str().starts_with("success")),
        "{outcome:?}"
    );
    let levels = rows::<TextLogLevel>(
        store,
        "episode/outcome",
        rerun::TextLog::descriptor_level().component,
    );
    assert_eq!(levels.len(), 1);

    // Which simulator ids are the goal sphere, from the file's own AnnotationContext.
    let ctx = rows::<AnnotationContext>(
        store,
        "world/cameras",
        rerun::AnnotationContext::descriptor_context().component,
    );
    let ctx = &ctx
        .first()
        .expect("an AnnotationContext on world/cameras")
        .1[0];
    let goal_ids: Vec<u16> = ctx
        .0
        .iter()
        .filter(|e| e.class_description.info.label.as_ref().map(|l| l.as_str()) == Some("goal"))
        .map(|e| e.class_id.0)
        .collect();
    assert_eq!(goal_ids.len(), 1, "one goal id in the annotation context");
    for name in ["cube", "robot (panda_hand)", "table", "ground"] {
        assert!(
            ctx.0
                .iter()
                .any(|e| e.class_description.info.label.as_ref().map(|l| l.as_str()) == Some(name)),
            "annotation context lacks {name}"
        );
    }

    for cam in ["base", "side"] {
        let root = format!("world/cameras/{cam}");
        let segs = rows::<ImageBuffer>(
            store,
            &format!("{root}/segmentation"),
            rerun::SegmentationImage::descriptor_buffer().component,
        );
        let fmts = rows::<ImageFormat>(
            store,
            &format!("{root}/segmentation"),
            rerun::SegmentationImage::descriptor_format().component,
        );
        let goals = rows::<Position2D>(
            store,
            &format!("{root}/goal"),
            rerun::Points2D::descriptor_positions().component,
        );
        assert!(segs.len() > 50, "{cam}: {} segmentation frames", segs.len());
        let width = fmts[0].1[0].width;
        assert_eq!(width, 224);
        // Compare where the marker is fully in view: at least 90% of its largest area.
        let frames: Vec<(i64, Vec<u16>)> = segs
            .iter()
            .map(|(t, b)| {
                (
                    *t,
                    b[0].0
                         .0
                        .iter()
                        .as_slice()
                        .chunks_exact(2)
                        .map(|c| u16::from_le_bytes([c[0], c[1]]))
                        .collect(),
                )
            })
            .collect();
        let areas: Vec<usize> = frames
            .iter()
            .map(|(_, s)| mask_stats(s, width, &goal_ids).map_or(0, |m| m.pixels))
            .collect();
        let max_area = *areas.iter().max().unwrap();
        assert!(
            max_area > 30,
            "{cam}: the goal marker is never visible (max {max_area} px)"
        );
        let mut checked = 0;
        for ((t, seg), area) in frames.iter().zip(&areas) {
            if (*area as f64) < 0.9 * max_area as f64 {
                continue;
            }
            let m = mask_stats(seg, width, &goal_ids).unwrap();
            let p = goals
                .iter()
                .find(|(gt, _)| gt == t)
                .unwrap_or_else(|| panic!("{cam}: no goal point at step {t}"))
                .1[0];
            let err = ((p.x() as f64 - m.centroid[0]).powi(2)
                + (p.y() as f64 - m.centroid[1]).powi(2))
            .sqrt();
            assert!(
                err < 3.0,
                "{cam} step {t}: projected goal {p:?} is {err:.2} px from the marker centroid {:?}",
                m.centroid
            );
            checked += 1;
        }
        assert!(checked > 0, "{cam}: no frame with the marker fully visible");
    }
}

#[test]
fn unknown_env_lists_the_valid_ids() {
    let o = run(&["record", "--env", "PushCube-v1", "--out", "/tmp/never.rrd"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("PickCube-v1") && err.contains("StackCube-v1"),
        "{err}"
    );
}

#[test]
fn unwritable_out_fails_before_simulating() {
    // Without a venv the simulator could not even start: failing on --out proves the order.
    let o = bin()
        .args(["record", "--out", "/proc/slotscope/out.rrd"])
        .env("SLOTSCOPE_VENV", "/nonexistent-venv")
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--out") && !err.contains("venv"), "{err}");
}

#[test]
fn missing_venv_names_the_setup_command() {
    let dir = scratch("novenv");
    let o = bin()
        .args(["record", "--out", dir.join("x.rrd").to_str().unwrap()])
        .env("SLOTSCOPE_VENV", "/nonexistent-venv")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("/nonexistent-venv") && err.contains("scripts/setup.sh"),
        "{err}"
    );
}

#[test]
fn no_vulkan_device_names_the_mesa_package() {
    let dir = scratch("novulkan");
    let o = bin()
        .args([
            "record",
            "--episodes",
            "1",
            "--out",
            dir.join("x.rrd").to_str().unwrap(),
        ])
        .env("VK_ICD_FILENAMES", "/nonexistent/icd.json")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("mesa-vulkan-drivers") && err.contains("bookworm-backports"),
        "{err}"
    );
}

#[test]
fn python_exceptions_carry_their_traceback() {
    let dir = scratch("traceback");
    let o = run(&[
        "record",
        "--resolution",
        "100",
        "--episodes",
        "1",
        "--out",
        dir.join("x.rrd").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("ValueError: resolution must be 128 or 224"),
        "{err}"
    );
    assert!(
        err.contains("Traceback (most recent call last)") && err.contains("session.py"),
        "{err}"
    );
}

#[test]
fn ctrl_c_keeps_finished_episodes_readable() {
    use std::io::{BufRead, BufReader};
    let dir = scratch("sigint");
    let out = dir.join("int.rrd");
    let mut child = bin()
        .args([
            "record",
            "--episodes",
            "3",
            "--resolution",
            "128",
            "--out",
            out.to_str().unwrap(),
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let mut seen = Vec::new();
    for line in BufReader::new(stderr).lines() {
        let line = line.unwrap();
        seen.push(line.clone());
        if line.starts_with("seed 10000:") {
            // The first episode is finished: interrupt the second.
            unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
        }
    }
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(130), "{seen:?}");
    let recs = recordings(&out);
    assert!(
        !recs.is_empty() && recs.len() < 3,
        "{} recordings",
        recs.len()
    );
    let finished = recs.iter().filter(|s| {
        rows::<rerun::components::Text>(
            s,
            "episode/outcome",
            rerun::TextLog::descriptor_text().component,
        )
        .iter()
        .any(|(_, t)| t[0].as_str().starts_with("success"))
    });
    assert!(
        finished.count() >= 1,
        "the finished episode is not in the file"
    );
}

#[test]
fn same_seed_and_actions_give_identical_observations() {
    let actions = plan_expert(EnvId::PickCube, 10002)
        .unwrap()
        .expect("a plan");
    let mut config = SimConfig::new(EnvId::PickCube);
    config.resolution = 128;
    let mut sim = Sim::new(config).unwrap();
    let run = |sim: &mut Sim| {
        let mut obs = vec![sim.reset(10002).unwrap()];
        for a in &actions[..30] {
            obs.push(sim.step(a).unwrap());
        }
        (obs, sim.state().unwrap())
    };
    let (a, sa) = run(&mut sim);
    sim.reset(10007).unwrap(); // another episode in between
    let (b, sb) = run(&mut sim);
    assert_eq!(sa, sb, "simulator states differ");
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.qpos, y.qpos);
        assert_eq!(x.tcp, y.tcp);
        for (cx, cy) in x.cameras.iter().zip(&y.cameras) {
            assert!(
                cx.rgb == cy.rgb,
                "{} rgb differs at step {}",
                cx.name,
                x.elapsed_steps
            );
            assert!(
                cx.segmentation == cy.segmentation,
                "{} segmentation differs",
                cx.name
            );
        }
    }
    // Different seeds do differ.
    let other = sim.reset(10003).unwrap();
    assert_ne!(other.goal, a[0].goal);
}

#[test]
fn bridge_observation_matches_the_simulator_conventions() {
    let mut sim = Sim::new(SimConfig::new(EnvId::StackCube)).unwrap();
    let obs = sim.reset(10000).unwrap();
    assert_eq!(obs.cameras.len(), 2);
    assert_eq!(obs.cameras[0].name, "base_camera");
    assert_eq!(obs.cameras[1].name, "side_camera");
    for c in &obs.cameras {
        assert_eq!((c.width(), c.height()), (224, 224));
        assert_eq!(c.rgb.len(), 224 * 224 * 3);
        assert_eq!(c.segmentation.len(), 224 * 224);
        // fov π/2 at 224²: fx = fy = 112, principal point at the centre.
        let ([fx, fy], [cx, cy]) = c.camera.focal_and_principal();
        assert!(
            (fx - 112.0).abs() < 1e-3
                && (fy - 112.0).abs() < 1e-3
                && (cx - 112.0).abs() < 1e-3
                && (cy - 112.0).abs() < 1e-3
        );
        // The StackCube goal (cubeB + 4 cm) is in view of both cameras.
        assert!(c
            .camera
            .project(obs.goal.map(f64::from))
            .unwrap()
            .in_image(224, 224));
    }
    assert!(!obs.is_grasped && !obs.success && obs.elapsed_steps == 0);
    assert!(sim
        .segmentation()
        .segments
        .iter()
        .any(|s| s.name == "cubeB"));
    let a = [0.0f32; 8];
    let mut bad = a;
    bad[2] = f32::NAN;
    assert!(sim.step(&bad).unwrap_err().to_string().contains("finite"));
}

/// Steps `actions` from `seed` through the bridge, letting `edit` change each action given
/// the observation before it, and returns the trace.
fn rollout(
    sim: &mut Sim,
    seed: u64,
    actions: &[[f32; 8]],
    mut edit: impl FnMut(usize, &slotscope_core::Observation, &mut [f32; 8]),
) -> slotscope_core::taxonomy::EpisodeTrace {
    let mut trace = slotscope_core::taxonomy::EpisodeTrace::new(seed);
    let mut obs = sim.reset(seed).unwrap();
    for (t, a) in actions.iter().enumerate() {
        let mut a = *a;
        edit(t, &obs, &mut a);
        obs = sim.step(&a).unwrap();
        trace.push(&a, &obs);
    }
    trace
}

#[test]
fn taxonomy_on_real_episodes_through_the_bridge() {
    use slotscope_core::taxonomy::{classify, Label, Thresholds};
    let th = slotscope::taxonomy::load_thresholds(&slotscope::taxonomy::default_config()).unwrap();
    assert_eq!(
        th,
        Thresholds::default(),
        "the committed config and the defaults agree"
    );
    let seed = 10004;
    let actions = plan_expert(EnvId::PickCube, seed).unwrap().expect("a plan");
    let mut config = SimConfig::new(EnvId::PickCube);
    config.resolution = 128;
    let mut sim = Sim::new(config).unwrap();

    let expert = classify(&rollout(&mut sim, seed, &actions, |_, _, _| {}), &th).unwrap();
    assert_eq!(expert.label, Label::Success, "{expert:?}");

    let never_closed = rollout(&mut sim, seed, &actions, |_, _, a| a[7] = 1.0);
    let c = classify(&never_closed, &th).unwrap();
    assert_eq!(c.label, Label::NoGrasp, "{c:?}");

    // Open the gripper 3 steps after the first grasp and keep it open.
    let mut grasped_at = None;
    let dropped = rollout(&mut sim, seed, &actions, |t, obs, a| {
        if obs.is_grasped && grasped_at.is_none() {
            grasped_at = Some(t);
        }
        if grasped_at.is_some_and(|g| t >= g + 3) {
            a[7] = 1.0;
        }
    });
    let c = classify(&dropped, &th).unwrap();
    assert_eq!(c.label, Label::Drop, "{c:?}");
    assert!(c.deciding_step.unwrap() > grasped_at.unwrap(), "{c:?}");
}

#[test]
fn record_writes_traces_that_taxonomy_classifies() {
    let dir = scratch("traces");
    let (out, traces) = (dir.join("t.rrd"), dir.join("t.jsonl"));
    let o = run(&[
        "record",
        "--episodes",
        "1",
        "--seed",
        "10005",
        "--resolution",
        "128",
        "--max-steps",
        "20",
        "--out",
        out.to_str().unwrap(),
        "--traces",
        traces.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    // Cut at 20 steps the expert has not placed the cube: a failure with a label.
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("failure after 20 steps") && stderr.contains("--max-steps 20"),
        "{stderr}"
    );
    let o = run(&["taxonomy", traces.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let table = String::from_utf8_lossy(&o.stdout);
    for want in [
        "10005",
        "Success",
        "Idle",
        "No-Grasp",
        "Drop",
        "Near-Miss",
        "Unknown",
        "share of failures",
    ] {
        assert!(table.contains(want), "{want:?} missing:\n{table}");
    }
    // The label is in the recording too.
    let recs = recordings(&out);
    let tax = rows::<rerun::components::Text>(
        &recs[0],
        "episode/taxonomy",
        rerun::TextLog::descriptor_text().component,
    );
    assert_eq!(tax.len(), 1, "{tax:?}");
    let bad = dir.join("bad.jsonl");
    std::fs::write(&bad, "{\"seed\": 1}\n").unwrap();
    let o = run(&["taxonomy", bad.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("bad.jsonl:1"),
        "{}",
        text(&o)
    );
}

#[test]
fn demos_are_maniskill_trajectories_and_resume() {
    let dir = scratch("demos");
    let out = dir.join("PickCube-v1");
    let o = run(&[
        "demos",
        "--count",
        "2",
        "--seeds",
        "0..9999",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let o = run(&["demos", "--count", "3", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("3/3"),
        "{}",
        text(&o)
    );
    // Every kept seed exactly once across the part files, in ManiSkill's JSON layout.
    let mut seeds = Vec::new();
    let mut parts = Vec::new();
    for e in std::fs::read_dir(&out).unwrap().flatten() {
        let p = e.path();
        if p.extension().is_some_and(|x| x == "json")
            && p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with("part-")
        {
            let j: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
            assert_eq!(j["env_info"]["env_id"], "PickCube-v1");
            assert_eq!(j["env_info"]["env_kwargs"]["control_mode"], "pd_joint_pos");
            for ep in j["episodes"].as_array().unwrap() {
                assert_eq!(ep["success"], true);
                seeds.push(ep["episode_seed"].as_u64().unwrap());
            }
            parts.push(p.with_extension("h5"));
        }
    }
    seeds.sort();
    assert_eq!(seeds, vec![0, 1, 2]);
    // ManiSkill's own tool replays them.
    let py = rerun_cli().parent().unwrap().join("python");
    let o = std::process::Command::new(py)
        .args([
            "-m",
            "mani_skill.trajectory.replay_trajectory",
            "-b",
            "physx_cpu",
            "--traj-path",
        ])
        .arg(&parts[0])
        .output()
        .unwrap();
    let all = text(&o);
    assert!(
        o.status.success() && all.contains("100.00% demos saved"),
        "{all}"
    );
    // Held-out seeds are refused.
    let o = run(&[
        "demos",
        "--count",
        "1",
        "--seeds",
        "9990..10010",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("held-out evaluation seeds"),
        "{}",
        text(&o)
    );
}

#[test]
fn record_with_spot_logs_slot_masks_and_patch_counts() {
    let fixtures = encoder_weights();
    let dir = scratch("slots");
    let out = dir.join("slots.rrd");
    let weights = fixtures.join("checkpoint.pt.tar");
    let o = run(&[
        "record",
        "--episodes",
        "1",
        "--max-steps",
        "2",
        "--encoder",
        "spot",
        "--weights",
        weights.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let recs = recordings(&out);
    let store = &recs[0];
    for cam in ["base", "side"] {
        let masks = rows::<ImageBuffer>(
            store,
            &format!("world/cameras/{cam}/slots"),
            rerun::SegmentationImage::descriptor_buffer().component,
        );
        let fmts = rows::<ImageFormat>(
            store,
            &format!("world/cameras/{cam}/slots"),
            rerun::SegmentationImage::descriptor_format().component,
        );
        assert_eq!(masks.len(), 3, "{cam}: one mask per frame (steps 0..=2)");
        // Upsampled to exactly the image grid, one slot class (1..=7) per pixel.
        assert_eq!((fmts[0].1[0].width, fmts[0].1[0].height), (224, 224));
        let px = &masks[0].1[0].0 .0;
        assert_eq!(px.len(), 224 * 224);
        assert!(px.iter().all(|&v| (1..=7).contains(&v)));
        let counts = rows::<rerun::components::TensorData>(
            store,
            &format!("slots/{cam}/patch_counts"),
            rerun::BarChart::descriptor_values().component,
        );
        assert_eq!(counts.len(), 3);
        for (_, c) in &counts {
            let rerun::datatypes::TensorBuffer::U32(v) = &c[0].0.buffer else {
                panic!("u32 counts")
            };
            assert_eq!(
                v.iter().sum::<u32>(),
                196,
                "{cam}: patch counts must sum to 196"
            );
        }
    }
}

/// Seeded encoder weights in the official formats, made once for this test binary.
fn encoder_weights() -> &'static std::path::Path {
    static DIR: std::sync::OnceLock<std::path::PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(|| generate_reference("encoders.py", "e2e-encoder-weights"))
}

#[test]
fn features_cache_every_frame_of_every_demo_and_resume() {
    let dir = scratch("features");
    let (demos, feats) = (dir.join("demos"), dir.join("features"));
    // Seed 2 is a short (50-step) PickCube demo.
    let o = run(&[
        "demos",
        "--count",
        "1",
        "--seeds",
        "2..2",
        "--out",
        demos.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let weights = encoder_weights().join("dino_official.pth");
    let args = [
        "features",
        "--demos",
        demos.to_str().unwrap(),
        "--encoder",
        "dino-cls",
        "--weights",
        weights.to_str().unwrap(),
        "--out",
        feats.to_str().unwrap(),
    ];
    let o = run(&args);
    assert!(o.status.success(), "{}", text(&o));
    let shard = candle_core::safetensors::load(
        feats.join("demo_00002.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let t = shard["actions"].dims()[0];
    assert!(t >= 40, "{t} frames");
    assert_eq!(
        shard["tokens"].dims(),
        &[t, 2, 768],
        "both cameras' CLS tokens per frame"
    );
    assert_eq!(shard["proprio"].dims(), &[t, 7]);
    assert_eq!(shard["goal_3d"].dims(), &[t, 3]);
    let exact = shard["goal_2d_exact"].to_vec2::<f32>().unwrap();
    let approx = shard["goal_2d_approx"].to_vec2::<f32>().unwrap();
    assert!(exact.iter().flatten().all(|v| (0.0..=1.0).contains(v)));
    let diff = exact[0]
        .iter()
        .zip(&approx[0])
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(
        diff > 1e-4 && diff < 0.1,
        "approximate calibration off by {diff}"
    );
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(feats.join("features.json")).unwrap())
            .unwrap();
    assert_eq!(
        manifest["replay_failures"].as_array().unwrap().len(),
        0,
        "the demo must replay successfully"
    );
    // A second run keeps the shard.
    let o = run(&args);
    assert!(o.status.success(), "{}", text(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("│ 1     ┆ 0       ┆ 1 "),
        "expected 1 demo, 0 written, 1 kept:\n{out}"
    );
    // … and a short tiny training run on them gives a loadable checkpoint.
    let run_dir = dir.join("run");
    let o = run(&[
        "train",
        "--features",
        feats.to_str().unwrap(),
        "--config",
        "tiny",
        "--epochs",
        "2",
        "--save-every",
        "1",
        "--batch-size",
        "16",
        "--out",
        run_dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let (_, cfg, _) =
        slotscope::train::load_checkpoint(&run_dir.join("ckpt_0002"), &candle_core::Device::Cpu)
            .unwrap();
    assert_eq!((cfg.visual_tokens, cfg.visual_dim), (2, 768));
    assert_eq!(
        std::fs::read_to_string(run_dir.join("seeds.json")).unwrap(),
        "[2]"
    );
}
