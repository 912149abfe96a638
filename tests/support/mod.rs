//! Helpers for the end-to-end tests: running the built binary and reading `.rrd` files back.

#![allow(dead_code)]

use rerun::external::re_log_types::StoreKind;
use rerun::{ChunkStore, ChunkStoreConfig, Component, ComponentIdentifier};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_slotscope"))
}

pub fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("running slotscope")
}

/// A fresh folder per test (replacing the previous run's, so /tmp does not fill up).
pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("slotscope-test-{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

pub fn text(o: &Output) -> String {
    format!(
        "stdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// The recordings (not blueprints) in an `.rrd` file, in recording-id order.
pub fn recordings(path: &Path) -> Vec<ChunkStore> {
    let mut f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let stores = ChunkStore::from_rrd_reader(&ChunkStoreConfig::ALL_DISABLED, &mut f)
        .expect("decoding the .rrd");
    stores
        .into_iter()
        .filter(|(id, _)| id.kind() == StoreKind::Recording)
        .map(|(_, s)| s)
        .collect()
}

/// The views of an `.rrd` file's blueprint, as (view class, origin without the leading `/`):
/// what the viewer shows when it opens the file.
pub fn blueprint_views(path: &Path) -> BTreeSet<(String, String)> {
    use rerun::blueprint::components::{ViewClass, ViewOrigin};
    let mut f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let stores = ChunkStore::from_rrd_reader(&ChunkStoreConfig::ALL_DISABLED, &mut f)
        .expect("decoding the .rrd");
    let (mut class, mut origin) = (BTreeMap::new(), BTreeMap::new());
    for (_, store) in stores
        .into_iter()
        .filter(|(id, _)| id.kind() == StoreKind::Blueprint)
    {
        for chunk in store.iter_physical_chunks() {
            let e = chunk.entity_path().to_string();
            for v in chunk.iter_component::<ViewClass>("ViewBlueprint:class_identifier".into()) {
                if let Some(c) = v.first() {
                    class.insert(e.clone(), c.0.as_str().to_owned());
                }
            }
            for v in chunk.iter_component::<ViewOrigin>("ViewBlueprint:space_origin".into()) {
                if let Some(o) = v.first() {
                    origin.insert(e.clone(), o.0.as_str().trim_start_matches('/').to_owned());
                }
            }
        }
    }
    class
        .into_iter()
        .filter_map(|(e, c)| Some((c, origin.get(&e)?.clone())))
        .collect()
}

pub fn entities(store: &ChunkStore) -> BTreeSet<String> {
    store
        .all_entities_sorted()
        .into_iter()
        .map(|e| e.to_string().trim_start_matches('/').to_owned())
        .collect()
}

/// Every (step, value batch) of one component on one entity, in step order.
/// Static rows come back with step `-1`.
pub fn rows<C: Component>(
    store: &ChunkStore,
    entity: &str,
    component: ComponentIdentifier,
) -> Vec<(i64, Vec<C>)> {
    let want = format!("/{entity}");
    let mut out = Vec::new();
    for chunk in store.iter_physical_chunks() {
        if chunk.entity_path().to_string() != want {
            continue;
        }
        let times = chunk.iter_component_indices("step".into(), component);
        let values = chunk.iter_component::<C>(component);
        for ((t, _row), v) in times.zip(values) {
            let step = if chunk.is_static() { -1 } else { t.as_i64() };
            out.push((step, v.to_vec()));
        }
    }
    out.sort_by_key(|(t, _)| *t);
    out
}

/// The `rerun` CLI from the venv (rerun-sdk 0.36.3).
pub fn rerun_cli() -> PathBuf {
    let venv = std::env::var_os("SLOTSCOPE_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(std::env::var_os("HOME").unwrap_or_else(|| "/root".into()))
                .join(".cache/slotscope/venv")
        });
    venv.join("bin/rerun")
}

/// Runs `tests/reference/{script}` (the venv's Python) into a fresh scratch folder.
pub fn generate_reference(script: &str, name: &str) -> PathBuf {
    let dir = scratch(name);
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/reference")
        .join(script);
    let py = rerun_cli().parent().unwrap().join("python");
    let o = Command::new(py)
        .arg(path)
        .arg("--out")
        .arg(&dir)
        .output()
        .unwrap();
    assert!(o.status.success(), "{script} failed: {}", text(&o));
    dir
}

/// This test binary's file name, so fixtures of two binaries running at once stay apart.
fn test_binary() -> String {
    std::env::current_exe()
        .ok()
        .and_then(|p| p.file_stem().map(|s| s.to_string_lossy().into_owned()))
        .unwrap_or_default()
}

/// Seeded encoder weights in the official formats, made once per test binary.
pub fn encoder_weights() -> &'static Path {
    static DIR: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        generate_reference("encoders.py", &format!("encoder-weights-{}", test_binary()))
    })
}

/// `demos → features (dino-cls, generated weights) → train (tiny, 2 epochs)` once per test
/// binary, in `{scratch}/{demos, features, run}`: the real three-command path to a checkpoint.
pub fn trained_run() -> &'static Path {
    static DIR: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let dir = scratch(&format!("trained-run-{}", test_binary()));
        let (demos, feats, run_dir) = (dir.join("demos"), dir.join("features"), dir.join("run"));
        short_demo(&demos);
        let weights = encoder_weights().join("dino_official.pth");
        let o = run(&[
            "features",
            "--demos",
            demos.to_str().unwrap(),
            "--encoder",
            "dino-cls",
            "--weights",
            weights.to_str().unwrap(),
            "--out",
            feats.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", text(&o));
        train_tiny(&feats, &run_dir, &[]);
        dir
    })
}

/// Max |a − b| over all elements (shapes must agree).
pub fn max_abs_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
    use candle_core::DType;
    assert_eq!(a.dims(), b.dims());
    let a = a.to_dtype(DType::F32).unwrap();
    let b = b.to_dtype(DType::F32).unwrap();
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// `train --config tiny` for 2 epochs (a checkpoint each) on `features` into `run_dir`.
pub fn train_tiny(features: &Path, run_dir: &Path, extra: &[&str]) {
    let mut args = vec![
        "train",
        "--features",
        features.to_str().unwrap(),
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
    ];
    args.extend_from_slice(extra);
    let o = run(&args);
    assert!(o.status.success(), "{}", text(&o));
}

/// The motion planner's demo of seed 2, a short (50-step) PickCube episode, into `out`.
pub fn short_demo(out: &Path) {
    let o = run(&[
        "demos",
        "--count",
        "1",
        "--seeds",
        "2..2",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
}

/// How many live processes have `needle` in their command line (a zombie's is empty).
pub fn processes_naming(needle: &str) -> usize {
    std::fs::read_dir("/proc")
        .unwrap()
        .flatten()
        .filter_map(|e| std::fs::read(e.path().join("cmdline")).ok())
        .filter(|c| String::from_utf8_lossy(c).contains(needle))
        .count()
}

/// Processes with a file under `dir` open: a dying process closes its files only after its
/// command line is gone (the kernel drops its memory first), so [`processes_naming`] alone
/// can miss one still holding a lock.
pub fn processes_holding(dir: &std::path::Path) -> usize {
    std::fs::read_dir("/proc")
        .unwrap()
        .flatten()
        .filter(|p| {
            std::fs::read_dir(p.path().join("fd")).is_ok_and(|fds| {
                fds.flatten()
                    .any(|fd| std::fs::read_link(fd.path()).is_ok_and(|t| t.starts_with(dir)))
            })
        })
        .count()
}

/// Runs the binary with `args`, waits for a stderr line containing `after`, sends it SIGTERM and
/// returns its exit status with everything it wrote to stderr (panics if it ends first).
pub fn sigterm_after(args: &[&str], after: &str) -> (std::process::ExitStatus, String) {
    use std::io::{BufRead, Read};
    let mut child = bin()
        .args(args)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = std::io::BufReader::new(child.stderr.take().unwrap());
    let mut seen = String::new();
    while !seen.contains(after) {
        let mut line = String::new();
        assert!(
            err.read_line(&mut line).unwrap() > 0,
            "it ended before {after:?}: {seen}"
        );
        seen.push_str(&line);
    }
    // SAFETY: kill(2) on our own child, not yet reaped.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
    err.read_to_string(&mut seen).unwrap();
    (child.wait().unwrap(), seen)
}
