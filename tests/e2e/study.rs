//! `slotscope study`: a 2-arm plan end to end, killed after its first arm and resumed.

use super::*;

/// A 2-arm plan (state tokens, no goal vs 2d-approx): 1 demo, 1 epoch, a 1-episode sweep,
/// 2 blocks of 1 episode, 12 steps.
fn two_state_arms(demos: &std::path::Path) -> String {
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
    )
}

/// Replaces `from` with `to` in the file at `path`.
fn edit(path: &std::path::Path, from: &str, to: &str) {
    let text = std::fs::read_to_string(path).unwrap();
    assert!(text.contains(from), "{}: no {from:?}", path.display());
    std::fs::write(path, text.replace(from, to)).unwrap();
}

#[test]
fn a_study_runs_its_arms_resumes_after_a_kill_and_draws_its_figures() {
    use std::os::unix::process::ExitStatusExt;
    let dir = scratch("study");
    let demos = dir.join("demos");
    short_demo(&demos);
    let plan = dir.join("plan.toml");
    std::fs::write(&plan, two_state_arms(&demos)).unwrap();
    let out = dir.join("out");
    let args = [
        "study",
        plan.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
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
        assert!(
            t.contains(&format!("state-none: {stage} done earlier")),
            "{t}"
        );
    }
    // The arms share the features of one (env, encoder); the second arm trains and evaluates.
    assert!(t.contains("state-2d: features done earlier"), "{t}");
    assert!(
        t.contains("state-2d: train (log:") && t.contains("state-2d: eval (log:"),
        "{t}"
    );

    // A trained run needs no features (a run carried to a new machine has none): the rerun
    // neither makes them nor trains, and the report stands.
    std::fs::remove_dir_all(out.join("features")).unwrap();
    let arms_of = || -> serde_json::Value {
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap())
                .unwrap();
        r["arms"].clone()
    };
    let before = arms_of();
    let o = run(&args);
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    assert!(
        t.contains("state-none: features not made: its run is trained"),
        "{t}"
    );
    assert!(
        !t.contains("features (log:") && !t.contains("train (log:"),
        "{t}"
    );
    assert!(!out.join("features").exists(), "no features made");
    assert_eq!(arms_of(), before);

    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let arms = r["arms"].as_array().unwrap();
    assert_eq!(arms.len(), 2);
    for a in arms {
        assert_eq!(a["done"], true, "{a}");
        assert_eq!(a["success_rates"].as_array().unwrap().len(), 2, "{a}");
        assert_eq!(a["episodes"], 2, "two blocks of one episode: {a}");
        assert_eq!(a["tokens_per_frame"], 3);
        let failures: u64 = a["failures"]
            .as_object()
            .unwrap()
            .values()
            .map(|v| v.as_u64().unwrap())
            .sum();
        assert_eq!(failures + a["successes"].as_u64().unwrap(), 2, "{a}");
        // The graded columns are the arm's own episodes: grasps and the median closest approach
        // of its reported blocks (the sweep block left out).
        let eval: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join(format!(
                "arms/{}/eval/report.json",
                a["arm"].as_str().unwrap()
            )))
            .unwrap(),
        )
        .unwrap();
        let reported: Vec<&serde_json::Value> = eval["blocks"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|b| b["name"].as_str().unwrap().starts_with("run "))
            .flat_map(|b| b["episodes"].as_array().unwrap())
            .collect();
        assert_eq!(reported.len(), 2, "{eval}");
        let grasped = reported
            .iter()
            .filter(|e| !e["first_grasp_step"].is_null())
            .count() as u64;
        assert_eq!(a["grasped"].as_u64(), Some(grasped), "{a}");
        let mut d: Vec<f64> = reported
            .iter()
            .map(|e| e["min_tcp_to_goal"].as_f64().unwrap())
            .collect();
        d.sort_by(f64::total_cmp);
        let closest = a["closest_median_m"].as_f64().unwrap();
        assert!((closest - 0.5 * (d[0] + d[1])).abs() < 1e-12, "{a}");
        assert!(closest > 0.0 && closest < 1.0, "{a}");
        let csv = std::fs::read_to_string(
            out.join(format!("arms/{}/run/loss.csv", a["arm"].as_str().unwrap())),
        )
        .unwrap();
        let last: f64 = csv
            .lines()
            .last()
            .unwrap()
            .split(',')
            .nth(1)
            .unwrap()
            .parse()
            .unwrap();
        // serde_json's default float parsing may land one ulp off the written value.
        assert!(
            (a["final_loss"].as_f64().unwrap() - last).abs() < 1e-12,
            "{a}"
        );
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("| state-2d | state | 2d-approx |"), "{md}");
    assert!(md.contains("| grasped | closest cm | train loss |"), "{md}");
    assert!(md.contains("| Near-Miss | Idle | Unknown |"), "{md}");
    for png in ["success.png", "taxonomy.png"] {
        let img = image::open(out.join(png)).unwrap_or_else(|e| panic!("{png}: {e}"));
        assert_eq!((img.width(), img.height()), (960, 540), "{png}");
        // Not a blank canvas: the bars and labels are drawn.
        let rgb = img.to_rgb8();
        let colored = rgb.pixels().filter(|p| p.0 != [255, 255, 255]).count();
        assert!(colored > 10_000, "{png}: {colored} non-white pixels");
    }

    // A plan that scores this study's runs on more episodes (`trained_in`) links the run in
    // and trains nothing; one whose training budget differs is refused before any work.
    let more = dir.join("more.toml");
    let bigger = two_state_arms(&demos)
        .replace("block_episodes = 1", "block_episodes = 2")
        .replace(
            "[budget]",
            &format!("trained_in = \"{}\"\n[budget]", out.display()),
        );
    let bigger = bigger[..bigger.find("[[arm]]\nname = \"state-2d\"").unwrap()].to_owned();
    std::fs::write(&more, &bigger).unwrap();
    let more_out = dir.join("more");
    let o = run(&[
        "study",
        more.to_str().unwrap(),
        "--out",
        more_out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    assert!(t.contains("state-none: features and train done in"), "{t}");
    assert!(!t.contains("state-none: train (log:"), "{t}");
    use std::os::unix::fs::MetadataExt;
    let inode = |p: std::path::PathBuf| std::fs::metadata(p).unwrap().ino();
    assert_eq!(
        inode(more_out.join("arms/state-none/run/ckpt_0001/trainer.json")),
        inode(out.join("arms/state-none/run/ckpt_0001/trainer.json")),
        "the checkpoint is linked, not copied"
    );
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(more_out.join("report.json")).unwrap())
            .unwrap();
    assert_eq!(
        r["arms"][0]["episodes"], 4,
        "two blocks of two episodes: {r}"
    );
    assert!(
        r["arms"][0]["seconds"]["train"].as_f64().unwrap() > 0.0,
        "{r}"
    );
    std::fs::write(&more, bigger.replace("epochs = 1", "epochs = 2")).unwrap();
    let o = run(&[
        "study",
        more.to_str().unwrap(),
        "--out",
        dir.join("refused").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        text(&o).contains("its training budget or weights differ"),
        "{}",
        text(&o)
    );
    assert!(
        !dir.join("refused/arms").exists(),
        "refused before any work"
    );

    // `--join` gathers arms of studies from their report.json into one report, pooled over
    // seeds: here both arms are state tokens on one budget but differ in goal, so two lines.
    let join = dir.join("together.toml");
    let pick = |arm: &str, label: &str| {
        format!(
            "[[section.arm]]\nreport = \"{}\"\narm = \"{arm}\"\nlabel = \"{label}\"\n",
            out.join("report.json").display()
        )
    };
    std::fs::write(
        &join,
        format!(
            "title = \"both\"\n[[section]]\nid = \"x\"\ntitle = \"the two arms\"\nnote = \"a note\"\n{}{}",
            pick("state-2d", "with goal"),
            pick("state-none", "no goal")
        ),
    )
    .unwrap();
    let joined = dir.join("joined");
    let join_args = [
        "study",
        join.to_str().unwrap(),
        "--join",
        "--out",
        joined.to_str().unwrap(),
    ];
    let o = run(&join_args);
    assert!(o.status.success(), "{}", text(&o));
    let md = std::fs::read_to_string(joined.join("together.md")).unwrap();
    let r2d = arms.iter().find(|a| a["arm"] == "state-2d").unwrap();
    let line = format!(
        "| with goal | state | 2d-approx | PickCube-v1 | 0 | 3 | B1 | 2 | {:.1} ± {:.1} |",
        r2d["mean"].as_f64().unwrap(),
        r2d["std"].as_f64().unwrap()
    );
    assert!(md.contains(&line), "{line}\n{md}");
    assert!(md.contains("| no goal | state | none |"), "{md}");
    assert!(
        md.contains("- B1: 1 demos, `tiny`, 1 epochs, batch 16"),
        "{md}"
    );
    assert!(
        md.contains("| state | none | PickCube-v1 | B1 | 0 |"),
        "{md}"
    );
    assert!(
        md.contains("a note") && md.contains("(together/x-success.png)"),
        "{md}"
    );
    let pooled: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(joined.join("together.json")).unwrap())
            .unwrap();
    assert_eq!(pooled["sections"][0]["pooled"].as_array().unwrap().len(), 2);
    for png in ["x-success.png", "x-taxonomy.png"] {
        let img =
            image::open(joined.join("together").join(png)).unwrap_or_else(|e| panic!("{png}: {e}"));
        assert_eq!((img.width(), img.height()), (960, 540), "{png}");
    }
    // An arm the report does not hold is named with the arms it does.
    edit(&join, "\"state-none\"", "\"nope\"");
    let o = run(&join_args);
    assert!(!o.status.success());
    assert!(
        text(&o).contains("has no arm \"nope\" (its arms: state-none, state-2d)"),
        "{}",
        text(&o)
    );

    // `--report --merge`: a folder that ran nothing takes the finished arms of a report.json
    // this plan wrote elsewhere; a report of another budget is refused.
    let merged = dir.join("merged");
    let merge_args = |from: &std::path::Path| {
        run(&[
            "study",
            plan.to_str().unwrap(),
            "--out",
            merged.to_str().unwrap(),
            "--report",
            "--merge",
            from.to_str().unwrap(),
        ])
    };
    let o = merge_args(&out.join("report.json"));
    assert!(o.status.success(), "{}", text(&o));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(merged.join("report.json")).unwrap())
            .unwrap();
    for (mine, theirs) in m["arms"].as_array().unwrap().iter().zip(arms) {
        for k in [
            "arm",
            "done",
            "episodes",
            "successes",
            "failures",
            "checkpoint",
        ] {
            assert_eq!(
                mine[k], theirs[k],
                "{k}: the merged rows are the other report's"
            );
        }
        let mean = |a: &serde_json::Value| a["mean"].as_f64().unwrap();
        assert!(
            (mean(mine) - mean(theirs)).abs() < 1e-9,
            "{mine} vs {theirs}"
        );
    }
    assert_eq!(m["merged"].as_object().unwrap().len(), 2, "{m}");
    let md = std::fs::read_to_string(merged.join("report.md")).unwrap();
    assert!(
        md.contains("Arms scored in another checkout (`--merge`): state-none from"),
        "{md}"
    );
    let o = merge_args(&more_out.join("report.json"));
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        text(&o).contains("the budget's values differ from"),
        "{}",
        text(&o)
    );
    let o = run(&[&args[..], &["--workers", "0"]].concat());
    assert!(!o.status.success());
    assert!(
        text(&o).contains("--workers 0: give at least 1"),
        "{}",
        text(&o)
    );

    // A budget of more demos than the folder holds stops after the features stage, before
    // any arm trains on fewer.
    let short = dir.join("short");
    let short_plan = dir.join("short.toml");
    std::fs::write(
        &short_plan,
        two_state_arms(&demos).replace("demos = 1", "demos = 2"),
    )
    .unwrap();
    let o = run(&[
        "study",
        short_plan.to_str().unwrap(),
        "--out",
        short.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        text(&o).contains("holds fewer than the budget's 2 demos"),
        "{}",
        text(&o)
    );
    assert!(!short.join("arms/state-none/run").exists());

    // `--arm` runs only the named arms (here: nothing left to do) and refuses an unknown one.
    let one = [&args[..], &["--arm", "state-2d"]].concat();
    let o = run(&one);
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    assert!(t.contains("state-2d: eval done earlier"), "{t}");
    assert!(!t.contains("state-none:"), "only the named arm: {t}");
    let o = run(&[&args[..], &["--arm", "nope"]].concat());
    assert!(!o.status.success());
    assert!(
        text(&o).contains("--arm nope: ") && text(&o).contains("state-none, state-2d"),
        "{}",
        text(&o)
    );

    // `--shard 1/2` takes every second arm from the second (here: state-2d, done already),
    // as each Slurm array task does; a shard out of range is refused.
    let o = run(&[&args[..], &["--shard", "1/2"]].concat());
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    assert!(t.contains("state-2d: eval done earlier"), "{t}");
    assert!(!t.contains("state-none:"), "only the second arm: {t}");
    let o = run(&[&args[..], &["--shard", "2/2"]].concat());
    assert!(!o.status.success());
    assert!(
        text(&o).contains("--shard 2/2: expected I/N"),
        "{}",
        text(&o)
    );

    // The same --out with an edited budget would keep results made under the old one:
    // refused, its plan.toml as it was.
    let kept = std::fs::read(out.join("plan.toml")).unwrap();
    edit(&plan, "block_episodes = 1", "block_episodes = 3");
    let o = run(&args);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        text(&o).contains("the budget's values differ from the plan"),
        "{}",
        text(&o)
    );
    assert_eq!(std::fs::read(out.join("plan.toml")).unwrap(), kept);
    edit(&plan, "block_episodes = 3", "block_episodes = 1");

    // A bad plan is refused in one line before any job.
    edit(
        &plan,
        "\"state\"\ngoal = \"none\"",
        "\"slots\"\ngoal = \"none\"",
    );
    let o = run(&args);
    assert!(!o.status.success());
    assert!(
        text(&o).contains("unknown encoder \"slots\""),
        "{}",
        text(&o)
    );
    // So is a value `train` would refuse only after the features stage.
    edit(&plan, "\"slots\"\ngoal", "\"state\"\ngoal");
    edit(&plan, "preset = \"tiny\"", "preset = \"smal\"");
    let o = run(&args);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        text(&o).contains("budget.preset \"smal\" (paper, small, tiny)"),
        "{}",
        text(&o)
    );
}

/// A SIGTERM to the study alone (`kill`, not a Ctrl-C to the whole group) stops the stage it
/// runs, instead of leaving the stage to run to its end and the study to wait for it.
#[test]
fn a_stopped_study_stops_its_running_stage() {
    let dir = scratch("study-stopped");
    let demos = dir.join("demos");
    short_demo(&demos);
    let plan = dir.join("plan.toml");
    std::fs::write(&plan, two_state_arms(&demos)).unwrap();
    let out = dir.join("out");
    let (status, seen) = sigterm_after(
        &[
            "study",
            plan.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        "state-none: features (log:",
    );
    assert_eq!(status.code(), Some(130), "a stop, not a failure: {seen}");
    assert!(
        seen.contains("interrupted in arm state-none's features"),
        "{seen}"
    );
    assert!(!out.join("arms/state-none/run").exists(), "{seen}");
    assert_eq!(
        processes_naming(out.to_str().unwrap()),
        0,
        "a stage outlived its stopped study"
    );
}

/// docs/study/report.md is what `study docs/study/report.toml --join` builds from the
/// committed studies' report.json files: regenerate it after a study changes.
#[test]
fn the_committed_study_report_is_its_join_file_rebuilt() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = scratch("study-join");
    let o = bin()
        .current_dir(&root)
        .args(["study", "docs/study/report.toml", "--join", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let built = std::fs::read_to_string(dir.join("report.md")).unwrap();
    let committed = std::fs::read_to_string(root.join("docs/study/report.md")).unwrap();
    assert!(
        built == committed,
        "docs/study/report.md is stale: run `scripts/slotscope study docs/study/report.toml --join`"
    );
    let json = |p: std::path::PathBuf| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    assert!(
        json(dir.join("report.json")) == json(root.join("docs/study/report.json")),
        "docs/study/report.json is stale: run `scripts/slotscope study docs/study/report.toml --join`"
    );
    for s in ["a", "b", "c"] {
        assert!(
            built.contains(&format!("(report/{s}-success.png)")),
            "{built}"
        );
        assert!(root
            .join(format!("docs/study/report/{s}-taxonomy.png"))
            .is_file());
    }
}

/// Single-node Slurm from Debian's slurm-wlm (scripts/setup.sh installs it): munged,
/// slurmctld and slurmd on this machine with a generated slurm.conf; stopped on drop.
struct Cluster {
    conf: std::path::PathBuf,
}

impl Cluster {
    fn start(dir: &std::path::Path) -> Result<Cluster, String> {
        let have = |b: &str| {
            std::process::Command::new("sh")
                .args(["-c", &format!("command -v {b}")])
                .output()
                .is_ok_and(|o| o.status.success())
        };
        for b in ["munged", "slurmctld", "slurmd", "sbatch", "scontrol"] {
            if !have(b) {
                return Err(format!(
                    "{b} not found (apt-get install slurm-wlm; scripts/setup.sh does)"
                ));
            }
        }
        if unsafe { libc::geteuid() } != 0 {
            return Err("the test cluster runs its daemons as root".into());
        }
        let host = String::from_utf8(
            std::process::Command::new("hostname")
                .output()
                .unwrap()
                .stdout,
        )
        .unwrap()
        .trim()
        .to_owned();
        for d in ["state", "spool", "log"] {
            std::fs::create_dir_all(dir.join(d)).unwrap();
        }
        let conf = dir.join("slurm.conf");
        let p = |d: &str| dir.join(d).display().to_string();
        std::fs::write(
            &conf,
            format!(
                "ClusterName=slotscope-test\nSlurmctldHost={host}\nSlurmUser=root\nSlurmdUser=root\n\
                 SlurmctldPort=6917\nSlurmdPort=6918\nAuthType=auth/munge\nStateSaveLocation={}\n\
                 SlurmdSpoolDir={}\nSlurmctldPidFile={}/slurmctld.pid\nSlurmdPidFile={}/slurmd.pid\n\
                 SlurmctldLogFile={}/slurmctld.log\nSlurmdLogFile={}/slurmd.log\n\
                 ProctrackType=proctrack/linuxproc\nTaskPlugin=task/none\nSelectType=select/cons_tres\n\
                 SelectTypeParameters=CR_Core\nReturnToService=2\nMpiDefault=none\n\
                 NodeName={host} CPUs=2 State=UNKNOWN\nPartitionName=test Nodes=ALL Default=YES MaxTime=INFINITE State=UP\n",
                p("state"), p("spool"), p("log"), p("log"), p("log"), p("log")
            ),
        )
        .unwrap();
        let sh = |cmd: &str| {
            std::process::Command::new("sh")
                .args(["-c", cmd])
                .env("SLURM_CONF", &conf)
                .output()
                .map_err(|e| e.to_string())
        };
        if !sh("pgrep -x munged >/dev/null")?.status.success() {
            sh("mkdir -p /run/munge && chown munge:munge /run/munge 2>/dev/null; munged --force")?;
        }
        let cluster = Cluster { conf: conf.clone() };
        sh("slurmctld -f \"$SLURM_CONF\" && slurmd -f \"$SLURM_CONF\"")?;
        for _ in 0..40 {
            let o = sh("sinfo -h -o %t")?;
            if String::from_utf8_lossy(&o.stdout).trim() == "idle" {
                return Ok(cluster);
            }
            std::thread::sleep(std::time::Duration::from_millis(500));
        }
        let log = std::fs::read_to_string(dir.join("log/slurmctld.log")).unwrap_or_default();
        Err(format!(
            "the daemons did not come up; slurmctld.log ends: {}",
            &log[log.len().saturating_sub(600)..]
        ))
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = std::process::Command::new("scontrol")
            .arg("shutdown")
            .env("SLURM_CONF", &self.conf)
            .output();
    }
}

#[test]
fn the_slurm_recipe_runs_a_study_as_a_job_array_and_a_report_job() {
    let dir = scratch("study-slurm");
    let cluster = match Cluster::start(&dir.join("slurm")) {
        Ok(c) => c,
        Err(why) => {
            eprintln!("SKIPPED: no single-node Slurm here: {why}");
            return;
        }
    };
    let demos = dir.join("demos");
    short_demo(&demos);
    let plan = dir.join("plan.toml");
    std::fs::write(&plan, two_state_arms(&demos)).unwrap();
    // Not made here: the recipe makes it before sbatch opens its logs there.
    let out = dir.join("out");
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let o = std::process::Command::new("bash")
        .arg(root.join("docs/study/slurm.sh"))
        .args([plan.to_str().unwrap(), out.to_str().unwrap(), "2"])
        .env("SLURM_CONF", &cluster.conf)
        .env("SLOTSCOPE_BIN", env!("CARGO_BIN_EXE_slotscope"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("2 tasks"), "{}", text(&o));
    let report = out.join("report.json");
    let start = std::time::Instant::now();
    while !report.is_file() {
        assert!(
            start.elapsed().as_secs() < 600,
            "no report after 10 min; logs: {:?}",
            std::fs::read_dir(&out)
                .unwrap()
                .flatten()
                .map(|e| e.file_name())
                .collect::<Vec<_>>()
        );
        std::thread::sleep(std::time::Duration::from_secs(2));
    }
    // The report job ran after both array tasks: both arms are in it, finished.
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    let arms = r["arms"].as_array().unwrap();
    assert_eq!(arms.len(), 2);
    assert!(arms.iter().all(|a| a["done"] == true), "{arms:?}");
    for task in 0..2 {
        let logs: Vec<String> = std::fs::read_dir(&out)
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with("slurm-") && n.ends_with(&format!("_{task}.log")))
            .collect();
        assert_eq!(logs.len(), 1, "array task {task}'s log");
    }
}
