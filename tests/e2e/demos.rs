//! Motion-planner demos: ManiSkill trajectories that resume and survive a hard kill.

use super::*;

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
