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
        "--policy",
        "expert",
        "--no-encoder",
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
        // One byte per id when they fit (they do here), else little-endian u16.
        let bytes_per_id = (segs[0].1[0].0 .0.len() / (224 * 224)) as usize;
        assert_eq!(bytes_per_id, 1, "{cam}: u8 segmentation ids");
        let frames: Vec<(i64, Vec<u16>)> = segs
            .iter()
            .map(|(t, b)| {
                let raw = b[0].0 .0.iter().as_slice();
                let ids = match bytes_per_id {
                    1 => raw.iter().map(|&v| v as u16).collect(),
                    _ => raw
                        .chunks_exact(2)
                        .map(|c| u16::from_le_bytes([c[0], c[1]]))
                        .collect(),
                };
                (*t, ids)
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

/// Counts that would panic, train nothing or overflow the seed range: one line naming the
/// flag, exit 1, nothing written.
#[test]
fn bad_counts_and_rates_are_refused_before_any_work() {
    let dir = scratch("bad-counts");
    let out = dir.join("out");
    let o_ = out.to_str().unwrap();
    let cases: [(&[&str], &str); 8] = [
        (&["record", "--out", "x.h5"], "pass --out x.rrd"),
        (
            &[
                "train",
                "--features",
                "nowhere",
                "--batch-size",
                "0",
                "--out",
                o_,
            ],
            "--batch-size 0",
        ),
        (
            &[
                "train",
                "--features",
                "nowhere",
                "--save-every",
                "0",
                "--out",
                o_,
            ],
            "--save-every 0",
        ),
        (
            &["train", "--features", "nowhere", "--lr", "NaN", "--out", o_],
            "--lr NaN",
        ),
        (&["eval", "--episodes", "0", "--out", o_], "--episodes 0"),
        (&["eval", "--max-steps", "0", "--out", o_], "--max-steps 0"),
        (&["eval", "--runs", "0", "--out", o_], "--runs 0"),
        (
            &[
                "eval",
                "--first-seed",
                "4294967290",
                "--runs",
                "2",
                "--out",
                o_,
            ],
            "below 2^32",
        ),
    ];
    for (args, want) in cases {
        let o = run(args);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {}", text(&o));
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(want), "{args:?}: {err}");
        assert!(!out.exists(), "{args:?} wrote {}", out.display());
    }
}

/// `features --device cuda` on a CPU-only build: the rebuild command, before any input is
/// read or output written.
#[test]
fn features_on_cuda_without_a_cuda_build_names_the_rebuild() {
    if cfg!(feature = "cuda") {
        return;
    }
    let out = scratch("features-cuda").join("out");
    let o = run(&[
        "features",
        "--frames",
        "/nonexistent-frames",
        "--encoder",
        "spot",
        "--weights",
        "/nonexistent.pt.tar",
        "--device",
        "cuda",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--features cuda") && !err.contains("nonexistent"),
        "{err}"
    );
    assert!(!out.exists(), "a refused run made {}", out.display());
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
        .args([
            "record",
            "--policy",
            "expert",
            "--no-encoder",
            "--out",
            dir.join("x.rrd").to_str().unwrap(),
        ])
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
            "--policy",
            "expert",
            "--no-encoder",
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
        "--policy",
        "expert",
        "--no-encoder",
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
    interrupt_keeps_finished_episodes(libc::SIGINT, "sigint");
}

/// `timeout`, `docker stop` and batch schedulers send SIGTERM: handled as Ctrl-C is.
#[test]
fn sigterm_keeps_finished_episodes_readable() {
    interrupt_keeps_finished_episodes(libc::SIGTERM, "sigterm");
}

fn interrupt_keeps_finished_episodes(signal: i32, name: &str) {
    use std::io::{BufRead, BufReader};
    let dir = scratch(name);
    let out = dir.join("int.rrd");
    let mut child = bin()
        .args([
            "record",
            "--policy",
            "expert",
            "--no-encoder",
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
            unsafe { libc::kill(child.id() as i32, signal) };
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
    let th =
        slotscope::session::load_thresholds(&slotscope::session::default_thresholds()).unwrap();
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
        "--policy",
        "expert",
        "--no-encoder",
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

/// A hard kill (kill -9, the OOM killer) in the middle of `demos`: the rerun keeps every demo
/// the killed run marked done, and each one the manifest lists can be read back.
#[test]
fn demos_survive_a_hard_kill() {
    let dir = scratch("demos-kill");
    let out = dir.join("PickCube-v1");
    let mut child = bin()
        .args([
            "demos",
            "--count",
            "60",
            "--seeds",
            "0..9999",
            "--out",
            out.to_str().unwrap(),
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let attempted = out.join("attempted.json");
    let count = || -> usize {
        std::fs::read_to_string(&attempted)
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .map_or(0, |v| v.as_object().map_or(0, |o| o.len()))
    };
    let t0 = std::time::Instant::now();
    while count() < 3 && t0.elapsed().as_secs() < 300 {
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    unsafe { libc::kill(child.id() as i32, libc::SIGKILL) };
    child.wait().unwrap();
    assert!(count() >= 3, "the killed run attempted {} seeds", count());
    let o = run(&["demos", "--count", "5", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("5/5"),
        "{}",
        text(&o)
    );
    // Every demo the part files list reads back: the state features see exactly 5.
    let feats = dir.join("features");
    let o = run(&[
        "features",
        "--demos",
        out.to_str().unwrap(),
        "--encoder",
        "state",
        "--out",
        feats.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let n = std::fs::read_dir(&feats)
        .unwrap()
        .flatten()
        .filter(|e| e.path().extension().is_some_and(|x| x == "safetensors"))
        .count();
    assert_eq!(n, 5, "{}", text(&o));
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
        "--compare",
        "dino-cls",
        "--soft-masks",
        "--precision",
        "bf16",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("in bf16"), "{}", text(&o));
    let recs = recordings(&out);
    let store = &recs[0];
    // --compare: the other encoder's view of the same frames under its own root.
    let have = entities(store);
    for e in [
        "compare/dino-cls/cameras/base/rgb",
        "compare/dino-cls/cameras/base/cls_attention",
        "compare/dino-cls/cameras/side/cls_attention",
        "slots/base/binding",
        "slots/base/binding/cube",
        "slots/side/binding/robot",
        "world/cameras/base/slots/0",
        "world/cameras/side/slots/6",
    ] {
        assert!(have.contains(e), "missing {e}; have {have:?}");
    }
    // The binding table: one row per slot, and the 7 per-slot IoUs of each object in [0, 1].
    let doc = rows::<rerun::components::Text>(
        store,
        "slots/base/binding",
        rerun::TextDocument::descriptor_text().component,
    );
    assert_eq!(doc.len(), 3, "one table per frame");
    assert!(
        doc[0].1[0].as_str().contains("| slot 6 |"),
        "{}",
        doc[0].1[0].as_str()
    );
    let ious = rows::<rerun::components::Scalar>(
        store,
        "slots/base/binding/robot",
        rerun::Scalars::descriptor_scalars().component,
    );
    assert_eq!(ious[0].1.len(), 7);
    assert!(ious
        .iter()
        .flat_map(|(_, v)| v)
        .all(|s| (0.0..=1.0).contains(&s.0 .0)));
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

#[test]
fn features_cache_every_frame_of_every_demo_and_resume() {
    let dir = trained_run();
    let (feats, weights) = (
        dir.join("features"),
        encoder_weights().join("dino_official.pth"),
    );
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
    let o = run(&[
        "features",
        "--demos",
        dir.join("demos").to_str().unwrap(),
        "--encoder",
        "dino-cls",
        "--weights",
        weights.to_str().unwrap(),
        "--out",
        feats.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("│ 1     ┆ 0       ┆ 1 "),
        "expected 1 demo, 0 written, 1 kept:\n{out}"
    );
    // … and the short tiny training run on them gave a loadable checkpoint.
    let run_dir = dir.join("run");
    let (_, cfg, _) =
        slotscope::session::load_checkpoint(&run_dir.join("ckpt_0002"), &candle_core::Device::Cpu)
            .unwrap();
    assert_eq!((cfg.visual_tokens, cfg.visual_dim), (2, 768));
    assert_eq!(
        std::fs::read_to_string(run_dir.join("seeds.json")).unwrap(),
        "[2]"
    );
}

/// The report's per-episode rows, without what may differ between runs of the same seeds.
fn episodes(report: &std::path::Path) -> Vec<serde_json::Value> {
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report.join("report.json")).unwrap())
            .unwrap();
    r["blocks"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|b| {
            let name = b["name"].clone();
            b["episodes"].as_array().unwrap().iter().map(move |e| {
                let mut e = e.clone();
                e["block"] = name.clone();
                e.as_object_mut().unwrap().remove("seconds"); // wall time
                e
            })
        })
        .collect()
}

/// Equal rows, floats within 1e-6 (a different thread count rounds differently).
fn same_rows(a: &[serde_json::Value], b: &[serde_json::Value]) {
    fn same(x: &serde_json::Value, y: &serde_json::Value) -> bool {
        match (x, y) {
            (serde_json::Value::Number(p), serde_json::Value::Number(q))
                if p.is_f64() || q.is_f64() =>
            {
                (p.as_f64().unwrap() - q.as_f64().unwrap()).abs() <= 1e-6
            }
            (serde_json::Value::Object(p), serde_json::Value::Object(q)) => {
                p.len() == q.len() && p.iter().all(|(k, v)| q.get(k).is_some_and(|w| same(v, w)))
            }
            _ => x == y,
        }
    }
    assert!(
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| same(x, y)),
        "rows differ:\n{a:?}\n{b:?}"
    );
}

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
    // Workers run one thread each (the others two): MKL sums in another order, so the
    // kinematic metrics may differ in the last digits; everything else is exact.
    let workers = eval(&["--workers", "2"], "workers");
    same_rows(&episodes(&workers), &want);
    assert_eq!(recordings(&workers.join("failures.rrd")).len(), 2);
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

#[test]
fn record_rolls_out_a_trained_policy() {
    let dir = scratch("record-policy");
    let ckpt = trained_run().join("run/ckpt_0002");
    let (out, traces) = (dir.join("p.rrd"), dir.join("t.jsonl"));
    let o = run(&[
        "record",
        "--policy",
        ckpt.to_str().unwrap(),
        "--episodes",
        "1",
        "--max-steps",
        "6",
        "--replan-every",
        "3",
        "--out",
        out.to_str().unwrap(),
        "--traces",
        traces.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let recs = recordings(&out);
    assert_eq!(recs.len(), 1);
    let actions = rows::<rerun::components::Scalar>(
        &recs[0],
        "policy/action/j1",
        rerun::Scalars::descriptor_scalars().component,
    );
    assert_eq!(actions.len(), 6, "one policy action per step");
    // The policy's CLS attention is logged every step (the debugger view).
    assert!(entities(&recs[0]).contains("world/cameras/base/cls_attention"));
    let trace: serde_json::Value = serde_json::from_str(
        std::fs::read_to_string(&traces)
            .unwrap()
            .lines()
            .next()
            .unwrap(),
    )
    .unwrap();
    assert_eq!(trace["actions"].as_array().unwrap().len(), 6);
    // A wrong encoder for the checkpoint is refused with the fix.
    let o = run(&[
        "record",
        "--policy",
        ckpt.to_str().unwrap(),
        "--encoder",
        "spot",
        "--out",
        dir.join("x.rrd").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("pass --encoder dino-cls"),
        "{}",
        text(&o)
    );
}

#[test]
fn segmentation_pooled_to_patches_puts_the_cube_where_it_is() {
    let mut sim = Sim::new(SimConfig::new(EnvId::PickCube)).unwrap();
    let obs = sim.reset(10000).unwrap();
    let cube = sim.segmentation().ids_of(slotscope_core::ObjectClass::Cube);
    for cam in &obs.cameras {
        let labels = slotscope_core::binding::pool_segmentation(
            &cam.segmentation,
            cam.width(),
            cam.height(),
            14,
            sim.segmentation(),
        );
        let m = mask_stats(&cam.segmentation, cam.width(), &cube).expect("the cube is in view");
        let patch = (m.centroid[1] as usize / 16) * 14 + m.centroid[0] as usize / 16;
        assert_eq!(
            labels[patch],
            slotscope_core::ObjectClass::Cube,
            "{}: the patch under the cube's centroid",
            cam.name
        );
        // The ~80-pixel cube owns a few patches, not zero (plain majority would give it none).
        let n = labels
            .iter()
            .filter(|l| **l == slotscope_core::ObjectClass::Cube)
            .count();
        assert!(
            (1..=4).contains(&n),
            "{}: {n} cube patches for {} px",
            cam.name,
            m.pixels
        );
    }
}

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

/// frames → train-encoder → features --frames, the bundled encoder's pipeline, on one demo:
/// shards hold the renders and pooled labels, training is reproducible and lowers the loss,
/// and features from cached frames equal features from a live replay.
#[test]
fn frames_feed_train_encoder_and_features() {
    let dir = scratch("frames");
    let demos = trained_run().join("demos");
    let frames = dir.join("frames");
    let o = run(&[
        "frames",
        "--demos",
        demos.to_str().unwrap(),
        "--out",
        frames.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let shard = candle_core::safetensors::load(
        frames.join("demo_00002.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let (rgb, labels) = (&shard["rgb"], &shard["labels"]);
    let t = shard["actions"].dim(0).unwrap();
    assert_eq!(rgb.dims(), &[t, 2, 224, 224, 3]);
    assert_eq!(labels.dims(), &[t, 2, 196]);
    // The episode shows the cube, the goal, the robot and the table (ObjectClass::ALL indices).
    let all: Vec<u8> = labels.flatten_all().unwrap().to_vec1().unwrap();
    for class in [1u8, 3, 4, 5] {
        assert!(all.contains(&class), "class {class} never labelled");
    }
    let train = |name: &str| {
        let out = dir.join(name);
        let o = run(&[
            "train-encoder",
            "--frames",
            frames.to_str().unwrap(),
            "--heldout",
            frames.to_str().unwrap(),
            "--stride",
            "5",
            "--heldout-stride",
            "25",
            "--epochs",
            "3",
            "--batch-size",
            "4",
            "--lr",
            "3e-3",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", text(&o));
        out
    };
    let (a, b) = (train("enc_a"), train("enc_b"));
    let wa = std::fs::read(a.join("encoder.safetensors")).unwrap();
    assert_eq!(
        wa,
        std::fs::read(b.join("encoder.safetensors")).unwrap(),
        "same data and seed, same weights"
    );
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("train.json")).unwrap()).unwrap();
    let loss: Vec<f64> = info["loss"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e[1].as_f64().unwrap())
        .collect();
    assert!(loss[2] < loss[0], "the mask loss falls: {loss:?}");
    let rows = info["binding"].as_array().unwrap();
    assert_eq!(rows.len(), 2, "{rows:?}");
    assert!(rows
        .iter()
        .any(|r| r["camera"] == "base_camera" && r["env"] == "PickCube-v1"));
    let weights = a.join("encoder.safetensors");
    let feats = |src: &str, path: &std::path::Path, out: &str| {
        let out = dir.join(out);
        let o = run(&[
            "features",
            src,
            path.to_str().unwrap(),
            "--encoder",
            "spot-small",
            "--weights",
            weights.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", text(&o));
        candle_core::safetensors::load(
            out.join("demo_00002.safetensors"),
            &candle_core::Device::Cpu,
        )
        .unwrap()
    };
    let live = feats("--demos", &demos, "feat_live");
    let cached = feats("--frames", &frames, "feat_cached");
    for k in ["tokens", "proprio", "goal_2d_exact", "actions"] {
        assert_eq!(live[k].dims(), cached[k].dims(), "{k}");
        let d = max_abs_diff(&live[k], &cached[k]);
        assert!(d <= 1e-5, "{k}: max |Δ| = {d}");
    }
    assert_eq!(live["tokens"].dims(), &[t, 14, 64]);
}

/// The main job's default: no model flags → the bundled policy drives with the bundled
/// encoder, on a held-out seed, and the recording carries its slot masks and a filled
/// binding table.
#[test]
fn record_with_no_model_flags_runs_the_bundled_models() {
    let dir = scratch("bundled");
    let out = dir.join("bundled.rrd");
    let o = run(&[
        "record",
        "--episodes",
        "1",
        "--max-steps",
        "12",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("pickcube-policy"), "{}", text(&o));
    let recs = recordings(&out);
    let store = &recs[0];
    let have = entities(store);
    for e in [
        "world/cameras/base/slots",
        "slots/base/binding",
        "slots/base/binding/cube",
        "slots/side/patch_counts",
    ] {
        assert!(have.contains(e), "missing {e}; have {have:?}");
    }
    let doc = rows::<rerun::components::Text>(
        store,
        "slots/base/binding",
        rerun::TextDocument::descriptor_text().component,
    );
    assert!(doc.len() >= 12, "one table per frame: {}", doc.len());
    assert!(
        doc[0].1[0].as_str().contains("| slot 6 |"),
        "{}",
        doc[0].1[0].as_str()
    );
    // Filled: the cube has a slot that overlaps it on most frames.
    let cube = rows::<rerun::components::Scalar>(
        store,
        "slots/base/binding/cube",
        rerun::Scalars::descriptor_scalars().component,
    );
    let bound = cube
        .iter()
        .filter(|(_, v)| v.iter().any(|s| s.0 .0 > 0.0))
        .count();
    assert!(
        bound * 2 > cube.len(),
        "the cube is bound on {bound} of {} frames",
        cube.len()
    );
}

mod gui {
    //! The desktop app through egui_kittest, on the real app state and the real worker.
    use egui_kittest::kittest::Queryable;
    use slotscope::gui::app::GuiApp;
    use slotscope::gui::state::{CameraView, EpisodeView, Layer, StepView};
    use slotscope::gui::worker::Worker;

    fn harness(app: GuiApp) -> egui_kittest::Harness<'static, GuiApp> {
        egui_kittest::Harness::builder()
            .with_size(egui::vec2(1500.0, 900.0))
            .build_ui_state(|ui, app: &mut GuiApp| app.ui(ui), app)
    }

    fn step(t: u32) -> StepView {
        StepView {
            step: t,
            cameras: vec![CameraView {
                name: "base_camera".into(),
                width: 224,
                height: 224,
                rgb: vec![90; 224 * 224 * 3],
                classes: vec![slotscope_core::ObjectClass::Table; 224 * 224],
                winners: Some(vec![2; 196]),
                patch_counts: Some(vec![0, 0, 196, 0, 0, 0, 0]),
                binding: None,
                goal_px: Some([100.0, 90.0]),
                marker_px: Some([101.0, 90.0]),
            }],
            tcp_to_goal: 0.2 - t as f64 * 0.01,
            is_grasped: t > 3,
            action: Some([t as f32 * 0.01; 8]),
        }
    }

    #[test]
    fn pressing_run_with_the_expert_adds_an_episode() {
        let app = GuiApp::new(Some(Worker::spawn(super::scratch("gui"), || {})));
        let mut h = harness(app);
        h.state_mut().state.settings.episodes = 1;
        h.state_mut().state.settings.max_steps = 4;
        h.run_steps(2);
        h.get_by_label("Run").click();
        let t0 = std::time::Instant::now();
        while !h.state().state.episodes.iter().any(|e| e.outcome.is_some()) {
            assert!(
                t0.elapsed().as_secs() < 300,
                "no episode finished: {:?}",
                h.state().state.error
            );
            std::thread::sleep(std::time::Duration::from_millis(100));
            h.step();
        }
        // The run's Done (with its finished recording) follows the episode's outcome.
        while h.state().state.recording.is_none() {
            assert!(t0.elapsed().as_secs() < 300, "the run never finished");
            std::thread::sleep(std::time::Duration::from_millis(100));
            h.step();
        }
        h.run_steps(3);
        let s = &h.state().state;
        assert_eq!(s.episodes.len(), 1, "{:?}", s.error);
        let e = &s.episodes[0];
        assert_eq!((e.seed, e.length), (10000, 4));
        assert_eq!(
            e.steps.len(),
            5,
            "frames for steps 0..=4, loaded for scrubbing"
        );
        assert_eq!(e.steps[0].cameras.len(), 2, "both cameras");
        assert!(e.trajectory.is_some(), "recorded for replay");
        h.get_by_label_contains("seed 10000 · 4 steps");
        assert!(s.recording.as_ref().is_some_and(|p| p.is_file()));
    }

    #[test]
    fn toggles_change_what_is_drawn_and_selecting_loads_the_scrubber() {
        let mut app = GuiApp::new(None);
        for (seed, n) in [(1u64, 3u32), (2, 7)] {
            app.state.episodes.push(EpisodeView {
                seed,
                steps: (0..=n).map(step).collect(),
                outcome: Some("failure".into()),
                label: Some(slotscope_core::taxonomy::Label::NoGrasp),
                length: n,
                ..Default::default()
            });
        }
        let mut h = harness(app);
        h.run_steps(2);
        h.get_by_label_contains("seed 2 · 7 steps").click();
        h.run_steps(2);
        assert_eq!(h.state().state.selected, Some(1));
        assert_eq!(
            h.state().state.scrub_max(),
            7,
            "the scrubber spans the selected episode"
        );
        let cam = h.state().state.current().unwrap().cameras[0].clone();
        let before = h.state().state.layers(&cam);
        assert!(before.contains(&Layer::Slots));
        let drawn = slotscope::gui::app::compose(&cam, &before);
        h.get_by_label("slot masks").click();
        h.get_by_label("segmentation").click();
        h.run_steps(2);
        let after = h.state().state.layers(&cam);
        assert!(
            !after.contains(&Layer::Slots) && after.contains(&Layer::Segmentation),
            "{after:?}"
        );
        assert_ne!(
            drawn.pixels,
            slotscope::gui::app::compose(&cam, &after).pixels,
            "the composed camera image changes"
        );
    }
}
