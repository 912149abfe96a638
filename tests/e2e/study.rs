//! `slotscope study`: a 2-arm plan end to end, killed after its first arm and resumed.

use super::*;

#[test]
fn a_study_runs_its_arms_resumes_after_a_kill_and_draws_its_figures() {
    use std::os::unix::process::ExitStatusExt;
    let dir = scratch("study");
    let demos = dir.join("demos");
    short_demo(&demos);
    let plan = dir.join("plan.toml");
    std::fs::write(
        &plan,
        format!(
            r#"name = "two arms"
[budget]
demos = 1
epochs = 1
save_every = 1
preset = "tiny"
batch_size = 16
sweep_episodes = 1
blocks = 2
block_episodes = 1
max_steps = 12

[demos]
"PickCube-v1" = "{}"

[[arm]]
name = "state-none"
encoder = "state"
goal = "none"

[[arm]]
name = "state-2d"
encoder = "state"
goal = "2d-approx"
"#,
            demos.display()
        ),
    )
    .unwrap();
    let out = dir.join("out");
    let args = ["study", plan.to_str().unwrap(), "--out", out.to_str().unwrap()];
    // SIGKILL once the first arm is evaluated: the rerun keeps all of its stages.
    let o = bin()
        .env("SLOTSCOPE_FAULT", "study:arm-done@1")
        .args(args)
        .output()
        .unwrap();
    assert_eq!(o.status.signal(), Some(libc::SIGKILL), "{}", text(&o));
    assert!(out.join("arms/state-none/eval/report.json").is_file());
    assert!(!out.join("arms/state-2d/eval/report.json").exists());
    let o = run(&args);
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    for stage in ["features", "train", "eval"] {
        assert!(t.contains(&format!("state-none: {stage} done earlier")), "{t}");
    }
    // The arms share the features of one (env, encoder); the second arm trains and evaluates.
    assert!(t.contains("state-2d: features done earlier"), "{t}");
    assert!(t.contains("state-2d: train (log:") && t.contains("state-2d: eval (log:"), "{t}");

    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let arms = r["arms"].as_array().unwrap();
    assert_eq!(arms.len(), 2);
    for a in arms {
        assert_eq!(a["done"], true, "{a}");
        assert_eq!(a["success_rates"].as_array().unwrap().len(), 2, "{a}");
        assert_eq!(a["episodes"], 2, "two blocks of one episode: {a}");
        assert_eq!(a["tokens_per_frame"], 3);
        let failures: u64 = a["failures"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
        assert_eq!(failures + a["successes"].as_u64().unwrap(), 2, "{a}");
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("| state-2d | state | 2d-approx |"), "{md}");
    for png in ["success.png", "taxonomy.png"] {
        let img = image::open(out.join(png)).unwrap_or_else(|e| panic!("{png}: {e}"));
        assert_eq!((img.width(), img.height()), (960, 540), "{png}");
        // Not a blank canvas: the bars and labels are drawn.
        let rgb = img.to_rgb8();
        let colored = rgb.pixels().filter(|p| p.0 != [255, 255, 255]).count();
        assert!(colored > 10_000, "{png}: {colored} non-white pixels");
    }

    // A bad plan is refused in one line before any job.
    std::fs::write(&plan, std::fs::read_to_string(&plan).unwrap().replace("\"state\"\ngoal = \"none\"", "\"slots\"\ngoal = \"none\"")).unwrap();
    let o = run(&args);
    assert!(!o.status.success());
    assert!(text(&o).contains("unknown encoder \"slots\""), "{}", text(&o));
}
