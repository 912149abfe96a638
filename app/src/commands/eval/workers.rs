//! `--workers N`: the plan's N shards as child processes of this binary (one simulator and
//! one encoder each, the cores split between them), their progress read from their
//! `episodes.jsonl`, their reports merged and their failures copied into this run's file.

use super::report::EpisodeLine;
use super::run::Executor;
use super::{merge_reports, BlockReport, Plan, Report};
use anyhow::{bail, Context, Result};
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::Ordering;
use std::time::Duration;

struct Worker {
    child: Child,
    dir: PathBuf,
    log: PathBuf,
    status: Option<std::process::ExitStatus>,
}

/// (episodes done, successes, counted) from a worker's episodes.jsonl so far.
fn progress(dir: &Path) -> (u64, usize, usize) {
    let Ok(f) = std::fs::File::open(dir.join("episodes.jsonl")) else {
        return (0, 0, 0);
    };
    let (mut n, mut ok, mut counted) = (0, 0, 0);
    for line in std::io::BufReader::new(f).lines().map_while(Result::ok) {
        if let Ok(e) = serde_json::from_str::<EpisodeLine>(&line) {
            n += 1;
            if !e.result.trivial {
                counted += 1;
                ok += usize::from(e.result.success);
            }
        }
    }
    (n, ok, counted)
}

pub fn run(
    plan: &Plan,
    n: usize,
    out: &Path,
    exec: &mut Executor,
) -> Result<(Vec<BlockReport>, bool)> {
    // A resumed phase may have fewer episodes left than workers, or none.
    let total: usize = plan.blocks.iter().map(|b| b.seeds.len()).sum();
    if total == 0 {
        return exec.run(plan, &super::resume::Earlier::default());
    }
    let n = n.min(total);
    let phase = std::fs::read_dir(out)
        .map(|d| {
            d.flatten()
                .filter(|e| e.file_name().to_string_lossy().starts_with("plan-"))
                .count()
        })
        .unwrap_or(0);
    let plan_path = out.join(format!("plan-{phase}.json"));
    let shared = Plan {
        run: Some(exec.run_id().to_owned()),
        ..plan.clone()
    };
    std::fs::write(&plan_path, serde_json::to_string_pretty(&shared)?)?;
    let exe = std::env::current_exe().context("locating this binary for the workers")?;
    // Split the cores: n processes of 2 threads each on 2 cores would only fight.
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
    let threads = (cores / n).max(1).to_string();
    let mut workers = Vec::new();
    for i in 0..n {
        let dir = out.join("workers").join(format!("{phase}-{i}"));
        std::fs::create_dir_all(&dir)?;
        let log = dir.join("log.txt");
        let mut cmd = Command::new(&exe);
        cmd.arg("eval")
            .arg("--plan")
            .arg(&plan_path)
            .arg("--shard")
            .arg(format!("{i}/{n}"))
            .arg("--out")
            .arg(&dir)
            .args(exec.counterfactual.then_some("--counterfactual"))
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(&log)?)
            .stderr(std::fs::File::options().append(true).open(&log)?);
        crate::child::dies_with_parent(&mut cmd);
        for var in [
            "RAYON_NUM_THREADS",
            "MKL_NUM_THREADS",
            "OPENBLAS_NUM_THREADS",
        ] {
            if std::env::var_os(var).is_none() {
                cmd.env(var, &threads);
            }
        }
        let child = cmd
            .spawn()
            .with_context(|| format!("starting worker {i} ({})", exe.display()))?;
        workers.push(Worker {
            child,
            dir,
            log,
            status: None,
        });
    }
    let bar = crate::term::bar(total as u64, "episodes");
    bar.enable_steady_tick(Duration::from_millis(200));
    let mut seen = 0;
    let mut forwarded = false;
    loop {
        for w in workers.iter_mut().filter(|w| w.status.is_none()) {
            w.status = w.child.try_wait()?;
        }
        // A SIGTERM to this process alone (a study stopping its stage, `kill`) reaches the
        // workers too: each ends after its episode, as on a Ctrl-C to the whole group.
        if !forwarded && exec.interrupted().load(Ordering::SeqCst) {
            forwarded = true;
            for w in workers.iter().filter(|w| w.status.is_none()) {
                crate::child::terminate(&w.child);
            }
        }
        let (mut done, mut ok, mut counted) = (0, 0, 0);
        for w in &workers {
            let (d, o, c) = progress(&w.dir);
            done += d;
            ok += o;
            counted += c;
        }
        bar.set_position(done);
        if done > seen {
            seen = done;
            // The parent killed while its workers have finished episodes of the phase.
            crate::fault::point("eval:workers-progress");
        }
        bar.set_message(format!(
            "{n} workers · success {ok}/{counted}{}",
            if counted > 0 {
                format!(" ({:.0} %)", 100.0 * ok as f64 / counted as f64)
            } else {
                String::new()
            }
        ));
        if workers.iter().all(|w| w.status.is_some()) {
            break;
        }
        std::thread::sleep(Duration::from_millis(300));
    }
    bar.finish_and_clear();
    let interrupted = exec.interrupted().load(Ordering::SeqCst);
    for (i, w) in workers.iter().enumerate() {
        let st = w.status.expect("finished");
        if !st.success() && !interrupted {
            let log = std::fs::read_to_string(&w.log).unwrap_or_default();
            let tail: Vec<&str> = log.lines().rev().take(15).collect();
            let tail: Vec<&str> = tail.into_iter().rev().collect();
            bail!(
                "worker {i} failed ({st}); its log {}:\n{}\nthe other workers' reports are kept in {}",
                w.log.display(),
                tail.join("\n"),
                out.join("workers").display()
            );
        }
    }
    let parts: Vec<Report> = workers
        .iter()
        .map(|w| Report::read(&w.dir))
        .collect::<Result<_>>()?;
    for w in &workers {
        exec.file()
            .append_rrd(&w.dir.join("failures.rrd"), |_| true)?;
        // A worker whose shard had no episode wrote no trajectory file.
        if w.dir.join("episodes.h5").is_file() && w.dir.join("episodes.json").is_file() {
            exec.worker_trajectories.push(w.dir.join("episodes.h5"));
        }
    }
    let merged = merge_reports(parts)?;
    exec.append_lines(&merged.blocks)?;
    Ok((merged.blocks, interrupted))
}
