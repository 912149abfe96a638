//! `features` and `frames`: every demo frame cached once, and the encoder trained on them.

use super::*;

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
    // Fine-tuning from it with the position term: the state tokens of the same demo give the
    // cube's position; the term falls, and the start is the trained encoder (its mask part
    // starts below the fresh run's).
    let state = dir.join("state");
    let o = run(&[
        "features",
        "--demos",
        demos.to_str().unwrap(),
        "--encoder",
        "state",
        "--out",
        state.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let tuned = dir.join("enc_pos");
    let o = run(&[
        "train-encoder",
        "--frames",
        frames.to_str().unwrap(),
        "--positions",
        state.to_str().unwrap(),
        "--init",
        a.join("encoder.safetensors").to_str().unwrap(),
        "--stride",
        "5",
        "--epochs",
        "3",
        "--batch-size",
        "4",
        "--lr",
        "3e-3",
        "--out",
        tuned.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let tinfo: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tuned.join("train.json")).unwrap()).unwrap();
    let curve = |k: &str| -> Vec<f64> {
        tinfo[k]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e[1].as_f64().unwrap())
            .collect()
    };
    let (total, pos) = (curve("loss"), curve("position_loss"));
    assert!(pos[2] < pos[0], "the position term falls: {pos:?}");
    assert!(
        total[0] - pos[0] < loss[0],
        "--init starts from the trained encoder: mask part {} vs fresh {}",
        total[0] - pos[0],
        loss[0]
    );
    let o = run(&[
        "train-encoder",
        "--frames",
        frames.to_str().unwrap(),
        "--positions",
        state.to_str().unwrap(),
        "--positions",
        state.to_str().unwrap(),
        "--out",
        dir.join("enc_bad").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        text(&o).contains("one `features --encoder state` folder per --frames folder"),
        "{}",
        text(&o)
    );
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
    // Another tokenization into the same --out would keep these shards as its own: refused,
    // the shards untouched.
    let shard = dir.join("feat_cached/demo_00002.safetensors");
    let before = std::fs::read(&shard).unwrap();
    let o = run(&[
        "features",
        "--frames",
        frames.to_str().unwrap(),
        "--encoder",
        "global",
        "--weights",
        weights.to_str().unwrap(),
        "--out",
        dir.join("feat_cached").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        text(&o).contains(
            "holds tokens of encoder \"spot-small\" (now \"global\"): give another --out"
        ),
        "{}",
        text(&o)
    );
    assert_eq!(std::fs::read(&shard).unwrap(), before);
}

#[test]
fn features_take_one_trajectory_file_as_well_as_a_folder() {
    let dir = scratch("features-file");
    let demos = dir.join("demos");
    short_demo(&demos);
    let part = std::fs::read_dir(&demos)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|x| x == "h5"))
        .unwrap();
    let out = dir.join("features");
    let o = run(&[
        "features",
        "--demos",
        part.to_str().unwrap(),
        "--encoder",
        "state",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(out.join("demo_00002.safetensors").is_file(), "{}", text(&o));
}
