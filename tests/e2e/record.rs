//! `slotscope record`: the layout, slots, traces, trained and bundled policies.

use super::*;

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
    // The 3D scene: the cube box rests on the table at step 0 (its centre 2 cm up); the
    // skeleton is the arm chain plus the two fingers.
    let boxes = rows::<rerun::components::Translation3D>(
        store,
        "world/objects",
        rerun::Boxes3D::descriptor_centers().component,
    );
    let z = boxes[0].1[0].0 .0[2];
    assert!((z - 0.02).abs() < 2e-3, "cube centre z = {z}");
    let strips = rows::<rerun::components::LineStrip3D>(
        store,
        "world/robot/skeleton",
        rerun::LineStrips3D::descriptor_strips().component,
    );
    assert_eq!(strips[0].1.len(), 3, "arm chain + two fingers");
    assert_eq!(strips[0].1[0].0.len(), 11, "link0 … hand_tcp");
    // The robot's meshes: logged once (11 links with a mesh), moved every step by their
    // link's pose — the hand's transform is where the skeleton's hand point is.
    let meshes = have
        .iter()
        .filter(|e| e.starts_with("world/robot/panda_") && e.ends_with("/mesh"))
        .count();
    assert_eq!(meshes, 11, "{have:?}");
    let blobs = rows::<rerun::components::Blob>(
        store,
        "world/robot/panda_link3/mesh",
        rerun::Asset3D::descriptor_blob().component,
    );
    assert_eq!(blobs.len(), 1, "the mesh is static: logged once");
    assert!(blobs[0].0 < 0, "static");
    let hand = rows::<rerun::components::Translation3D>(
        store,
        "world/robot/panda_hand",
        rerun::Transform3D::descriptor_translation().component,
    );
    let skeleton_hand = strips[0].1[0].0[9];
    let moved = hand
        .iter()
        .find(|(t, _)| *t == 0)
        .expect("the hand at step 0")
        .1[0];
    assert!(
        (0..3).all(|i| (moved.0 .0[i] - skeleton_hand.0[i]).abs() < 1e-6),
        "{moved:?} vs {skeleton_hand:?}"
    );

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
        "--attention-heads",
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

    // The policy's attention at each prediction (steps 0 and 10 of 12, re-planning every 10):
    // its shares per token kind cover the whole window, in the last block and the mean, and
    // in each of the last block's 4 heads (`--attention-heads`).
    let scalar = |e: &str| {
        rows::<rerun::components::Scalar>(store, e, rerun::Scalars::descriptor_scalars().component)
    };
    let roots = [
        "policy/attention".to_owned(),
        "policy/attention_mean".to_owned(),
    ]
    .into_iter()
    .chain((0..4).map(|h| format!("policy/attention_heads/{h}")));
    assert!(
        !have.contains("policy/attention_heads/4/proprio"),
        "the small policy has 4 heads"
    );
    for root in roots {
        let mut parts = vec![
            format!("{root}/proprio"),
            format!("{root}/goal"),
            format!("{root}/action"),
            format!("{root}/older_frames"),
        ];
        for cam in ["base", "side"] {
            parts.extend((0..7).map(|k| format!("{root}/{cam}/slot_{k}")));
        }
        let series: Vec<_> = parts.iter().map(|e| scalar(e)).collect();
        for (e, s) in parts.iter().zip(&series) {
            assert_eq!(
                s.iter().map(|r| r.0).collect::<Vec<_>>(),
                [0, 10],
                "{e}: one value per prediction"
            );
        }
        for i in 0..2 {
            let total: f64 = series.iter().map(|s| s[i].1[0].0 .0).sum();
            assert!(
                (total - 1.0).abs() < 1e-4,
                "{root} at prediction {i}: shares sum to {total}"
            );
        }
        assert!(have.contains(&format!("{root}/bars")), "{have:?}");
    }
    let views = blueprint_views(&out);
    for cam in ["base", "side"] {
        assert!(
            have.contains(&format!("world/cameras/{cam}/attention")),
            "{have:?}"
        );
        // Where the policy looked, per patch, in a view of its own; slots have no token norm.
        let view = |leaf: &str| ("Tensor".to_owned(), format!("world/cameras/{cam}/{leaf}"));
        assert!(views.contains(&view("attention")), "{views:?}");
        assert!(!views.contains(&view("token_norm")), "{views:?}");
    }
}

#[test]
fn record_with_a_pooled_tokenization_logs_its_token_norm_map() {
    let dir = scratch("record-grid");
    let out = dir.join("grid.rrd");
    let o = run(&[
        "record",
        "--policy",
        "expert",
        "--encoder",
        "grid-4x4",
        "--episodes",
        "1",
        "--max-steps",
        "3",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let stores = recordings(&out);
    let e = entities(&stores[0]);
    for cam in ["base", "side"] {
        assert!(
            e.contains(&format!("world/cameras/{cam}/token_norm")),
            "{e:?}"
        );
        assert!(
            !e.contains(&format!("slots/{cam}/patch_counts")),
            "no slots: {e:?}"
        );
        assert!(
            !e.contains(&format!("world/cameras/{cam}/cls_attention")),
            "{e:?}"
        );
    }
    // The viewer opens on them: a tensor view per camera (a 2D view does not draw tensors).
    let views = blueprint_views(&out);
    for cam in ["base", "side"] {
        let want = (
            "Tensor".to_owned(),
            format!("world/cameras/{cam}/token_norm"),
        );
        assert!(views.contains(&want), "{views:?}");
    }
    assert!(
        views.contains(&("2D".to_owned(), "world/cameras/base".to_owned())),
        "{views:?}"
    );
    // 16 cells painted over the 14×14 patches: at most 16 distinct values per frame, more than one.
    let t = rows::<rerun::components::TensorData>(
        &stores[0],
        "world/cameras/base/token_norm",
        rerun::archetypes::Tensor::descriptor_data().component,
    );
    let data = &t[0].1[0];
    let values: Vec<f32> = match &data.0.buffer {
        rerun::datatypes::TensorBuffer::F32(v) => v.to_vec(),
        b => panic!("{b:?}"),
    };
    assert_eq!(values.len(), 196);
    let mut distinct: Vec<u32> = values.iter().map(|v| v.to_bits()).collect();
    distinct.sort();
    distinct.dedup();
    assert!(
        (2..=16).contains(&distinct.len()),
        "{} distinct norms",
        distinct.len()
    );
}

#[test]
fn the_experts_counterfactual_is_logged_and_leaves_the_episode_unchanged() {
    let dir = scratch("record-counterfactual");
    let record = |name: &str, extra: &[&str]| {
        let out = dir.join(name);
        let mut args = vec![
            "record",
            "--episodes",
            "1",
            "--max-steps",
            "22",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let o = run(&args);
        assert!(o.status.success(), "{}", text(&o));
        recordings(&out).remove(0)
    };
    let with = record("with.rrd", &["--counterfactual"]);
    let without = record("without.rrd", &[]);
    let scalar = |s: &rerun::ChunkStore, e: &str| {
        rows::<rerun::components::Scalar>(s, e, rerun::Scalars::descriptor_scalars().component)
            .into_iter()
            .map(|(t, v)| (t, v[0].0 .0))
            .collect::<Vec<_>>()
    };
    // Bit-identical continuation: every action and joint reading the same.
    for e in [
        "policy/action/j1",
        "policy/action/j4",
        "policy/action/gripper",
        "robot/qpos/j2",
        "episode/tcp_to_goal",
    ] {
        assert_eq!(
            scalar(&with, e),
            scalar(&without, e),
            "{e} changed with --counterfactual"
        );
    }
    let have = entities(&with);
    for e in [
        "counterfactual/expert/j1",
        "counterfactual/policy/j1",
        "counterfactual/divergence",
        "world/counterfactual/expert_tcp",
        "world/counterfactual/policy_tcp",
        "world/cameras/base/counterfactual/expert",
    ] {
        assert!(have.contains(e), "missing {e}: {have:?}");
    }
    assert!(!entities(&without).contains("counterfactual/divergence"));
    // The predicted chunk's path is there without it: one per prediction.
    let chunk_steps: Vec<i64> = rows::<rerun::components::LineStrip3D>(
        &without,
        "world/chunk_tcp",
        rerun::LineStrips3D::descriptor_strips().component,
    )
    .into_iter()
    .map(|r| r.0)
    .collect();
    assert_eq!(chunk_steps, [0, 10, 20]);
    assert!(entities(&without).contains("world/cameras/side/chunk"));
    // One divergence per prediction (steps 0, 10, 20), finite; the expert's actions cover
    // the chunk's 10 steps after each.
    let d = scalar(&with, "counterfactual/divergence");
    assert_eq!(d.iter().map(|r| r.0).collect::<Vec<_>>(), [0, 10, 20]);
    assert!(d.iter().all(|r| r.1.is_finite() && r.1 >= 0.0), "{d:?}");
    let expert = scalar(&with, "counterfactual/expert/j1");
    assert!(expert.len() >= 20, "{} expert steps", expert.len());
}
