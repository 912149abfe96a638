//! Bad input and interruptions: one-line causes with the fix, nothing finished lost.

use super::*;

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
    // A bad resolution is refused before the simulator starts, in one line.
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
        err.contains("--resolution 100: must be 224") && !err.contains("Traceback"),
        "{err}"
    );
    // An exception inside Python (h5py on a corrupt trajectory file) surfaces with its
    // traceback and the file's name.
    let rec = dir.join("one.rrd");
    let o = run(&[
        "record",
        "--policy",
        "expert",
        "--no-encoder",
        "--episodes",
        "1",
        "--max-steps",
        "3",
        "--out",
        rec.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let h5 = rec.with_extension("h5");
    std::fs::write(&h5, b"not an HDF5 file at all").unwrap();
    let o = run(&[
        "replay",
        h5.to_str().unwrap(),
        "--out",
        dir.join("again.rrd").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("Python raised OSError"), "{err}");
    assert!(
        err.contains("Traceback (most recent call last)") && err.contains("trajectory.py"),
        "{err}"
    );
    assert!(
        err.contains(h5.to_str().unwrap()),
        "the file is named: {err}"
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

/// A record run that fails before its first episode (here: a checkpoint that is not one)
/// leaves an existing recording as it was, and no temporary file beside it.
#[test]
fn a_failed_record_keeps_the_old_recording() {
    let dir = scratch("keep-old-rrd");
    let out = dir.join("old.rrd");
    std::fs::write(&out, b"an earlier recording").unwrap();
    let o = run(&[
        "record",
        "--policy",
        dir.join("no-such-ckpt").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(text(&o).contains("not a checkpoint folder"), "{}", text(&o));
    assert_eq!(std::fs::read(&out).unwrap(), b"an earlier recording");
    let left: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(left, ["old.rrd"], "{left:?}");
}

/// A full disk: one line naming the file and ENOSPC, a non-zero exit, no hang (Rerun's
/// writer thread dies on ENOSPC and later log calls would wait forever). Needs a small
/// tmpfs: skipped, saying so, where mounting is not allowed.
#[test]
fn a_full_disk_names_enospc_and_the_file() {
    let dir = scratch("full-disk");
    let mnt = dir.join("mnt");
    std::fs::create_dir_all(&mnt).unwrap();
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=256k", "tmpfs"])
        .arg(&mnt)
        .output();
    if !mounted.as_ref().is_ok_and(|o| o.status.success()) {
        eprintln!("skipped: cannot mount a 256 KiB tmpfs here (needs root): {mounted:?}");
        return;
    }
    let out = mnt.join("x.rrd");
    let o = run(&[
        "record",
        "--policy",
        "expert",
        "--no-encoder",
        "--episodes",
        "1",
        "--resolution",
        "128",
        "--max-steps",
        "30",
        "--out",
        out.to_str().unwrap(),
    ]);
    let _ = std::process::Command::new("umount").arg(&mnt).status();
    assert!(!o.status.success());
    let t = text(&o);
    assert!(
        t.contains("ENOSPC") && t.contains(out.to_str().unwrap()),
        "{t}"
    );
}

#[test]
fn weights_with_a_nan_are_refused_by_name() {
    use candle_core::{Device, Tensor};
    let dir = scratch("nan-weights");
    let ckpt = dir.join("run/ckpt_0002");
    std::fs::create_dir_all(&ckpt).unwrap();
    let src = trained_run().join("run/ckpt_0002");
    for f in ["config.json", "normalization.json"] {
        std::fs::copy(src.join(f), ckpt.join(f)).unwrap();
    }
    for e in std::fs::read_dir(trained_run().join("run"))
        .unwrap()
        .flatten()
    {
        if e.path().is_file() {
            std::fs::copy(e.path(), dir.join("run").join(e.file_name())).unwrap();
        }
    }
    let mut w =
        candle_core::safetensors::load(src.join("model.safetensors"), &Device::Cpu).unwrap();
    let name = w
        .keys()
        .filter(|k| k.ends_with(".weight"))
        .min()
        .unwrap()
        .clone();
    let name = name.as_str();
    let t = &w[name];
    let mut v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    v[3] = f32::NAN;
    w.insert(
        name.into(),
        Tensor::from_vec(v, t.dims(), &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&w, ckpt.join("model.safetensors")).unwrap();
    let out = dir.join("eval");
    let o = run(&[
        "eval",
        "--policy",
        ckpt.to_str().unwrap(),
        "--episodes",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(name) && err.contains("1 non-finite"),
        "{}",
        text(&o)
    );
    assert!(
        !err.contains("Traceback"),
        "refused before the simulator started: {err}"
    );

    // The encoders' loader refuses the same way (a SPOT-named file with an infinity).
    let weights = encoder_weights().join("dino_official.pth");
    let mut enc = candle_core::pickle::read_all(&weights)
        .unwrap()
        .into_iter()
        .collect::<std::collections::HashMap<_, _>>();
    let key = "blocks.0.attn.qkv.weight";
    let t = &enc[key];
    let mut v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    v[0] = f32::INFINITY;
    enc.insert(
        key.into(),
        Tensor::from_vec(v, t.dims(), &Device::Cpu).unwrap(),
    );
    let bad = dir.join("dino-inf.safetensors");
    candle_core::safetensors::save(&enc, &bad).unwrap();
    let image = dir.join("gray.png");
    image::RgbImage::from_pixel(224, 224, image::Rgb([128, 128, 128]))
        .save(&image)
        .unwrap();
    let o = run(&[
        "encode",
        "--encoder",
        "dino-cls",
        "--weights",
        bad.to_str().unwrap(),
        "--image",
        image.to_str().unwrap(),
        "--out",
        dir.join("enc.safetensors").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        text(&o).contains(key) && text(&o).contains("non-finite"),
        "{}",
        text(&o)
    );
}

#[test]
fn demos_of_another_env_are_refused_with_the_env_to_pass() {
    // A real StackCube demo, replayed without --env (PickCube-v1 by default): its actions
    // would play out on the wrong task, so frames and features refuse before simulating.
    let dir = scratch("wrong-env");
    let demos = dir.join("stack");
    let o = run(&[
        "demos",
        "--env",
        "StackCube-v1",
        "--count",
        "1",
        "--seeds",
        "0..3",
        "--out",
        demos.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let d = demos.to_str().unwrap();
    for (args, out) in [
        (vec!["frames", "--demos", d], "frames"),
        (
            vec!["features", "--demos", d, "--encoder", "state"],
            "features",
        ),
    ] {
        let out = dir.join(out);
        let mut a = args.clone();
        a.extend(["--out", out.to_str().unwrap()]);
        let o = run(&a);
        assert_eq!(o.status.code(), Some(1), "{}", text(&o));
        assert!(
            text(&o).contains("holds StackCube-v1 demos, not PickCube-v1: pass --env StackCube-v1"),
            "{}",
            text(&o)
        );
        assert!(
            std::fs::read_dir(&out).map_or(0, |d| d.count()) == 0,
            "nothing written to {}",
            out.display()
        );
    }
    // With the env it names, the same command runs.
    let o = run(&[
        "features",
        "--demos",
        d,
        "--encoder",
        "state",
        "--env",
        "StackCube-v1",
        "--out",
        dir.join("ok").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
}
