//! Policy parity: the candle policy against a PyTorch policy with the same weights
//! (`tests/reference/policy.py`: LeRobot's VQ-BeT GPT names, buffers included). Tolerance:
//! action chunk max |Δ| ≤ 1e-5 (fp32); with bf16 dense layers, ≤ 1e-2 of the chunk's largest
//! value.

mod support;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use slotscope_core::policy::{GoalMode, Policy, PolicyConfig, PolicyInputs};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use support::*;

fn fixtures() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| generate_reference("policy.py", "policy"))
}

/// The reference policy for `name` and its recorded inputs and output.
fn reference_policy(goal: GoalMode, name: &str) -> (Policy, HashMap<String, Tensor>) {
    let dir = fixtures();
    let dev = Device::Cpu;
    let weights = dir.join(format!("policy_{name}.safetensors"));
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[weights], DType::F32, &dev).unwrap() };
    let policy = Policy::new(&PolicyConfig::paper(goal), vb).unwrap();
    let io =
        candle_core::safetensors::load(dir.join(format!("policy_{name}_io.safetensors")), &dev)
            .unwrap();
    (policy, io)
}

fn check(goal: GoalMode, name: &str) {
    let (policy, io) = reference_policy(goal, name);
    let inputs = PolicyInputs {
        visual: io["visual"].clone(),
        proprio: io["proprio"].clone(),
        goal: io.get("goal").cloned(),
    };
    let ours = policy.forward(&inputs, false).unwrap();
    assert_eq!(ours.dims(), &[3, 10, 8]);
    let d = max_abs_diff(&ours, &io["chunk"]);
    assert!(d <= 1e-5, "{name}: chunk max |Δ| = {d:e}");
}

#[test]
fn the_action_tokens_attention_is_the_gpts_own_softmax() {
    for (goal, name) in [(GoalMode::TwoDExact, "2d-exact"), (GoalMode::None, "none")] {
        let (policy, io) = reference_policy(goal, name);
        let inputs = PolicyInputs {
            visual: io["visual"].clone(),
            proprio: io["proprio"].clone(),
            goal: io.get("goal").cloned(),
        };
        let att = policy.attention(&inputs).unwrap();
        let cfg = policy.config();
        assert_eq!(
            att.dims(),
            &[3, cfg.n_layer, cfg.n_head, cfg.block_size()],
            "{name}"
        );
        let d = max_abs_diff(&att, &io["attention"]);
        assert!(
            d <= 1e-6,
            "{name}: attention max |Δ| = {d:e} against PyTorch"
        );
        let sums = att
            .sum(3)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(
            sums.iter().all(|s| (s - 1.0).abs() < 1e-5),
            "{name}: rows sum to 1"
        );
        // Its shares per token kind add up to the whole window.
        let one = att.get(0).unwrap();
        let (last, mean) =
            slotscope_core::policy::attention::Shares::last_and_mean(&one, cfg, 2).unwrap();
        for s in [last, mean] {
            assert!((s.total() - 1.0).abs() < 1e-5, "{name}: {s:?}");
            assert_eq!(s.goal.is_some(), goal != GoalMode::None);
        }
    }
}

#[test]
fn paper_policy_with_the_2d_goal_matches_pytorch() {
    check(GoalMode::TwoDExact, "2d-exact");
}

#[test]
fn paper_policy_without_a_goal_token_matches_pytorch() {
    check(GoalMode::None, "none");
}

#[test]
fn paper_policy_with_the_3d_oracle_matches_pytorch() {
    check(GoalMode::ThreeDOracle, "3d-oracle");
}

/// bf16 dense layers (AMX through MKL) against PyTorch fp32: the chunk within bf16 rounding
/// (relative to its largest value), and not the fp32 result (the bf16 path really ran).
#[test]
fn paper_policy_in_bf16_stays_within_bf16_tolerance_of_pytorch_fp32() {
    let (policy, io) = reference_policy(GoalMode::TwoDExact, "2d-exact");
    let policy = policy
        .with_precision(slotscope_core::encoders::Precision::Bf16)
        .unwrap();
    let inputs = PolicyInputs {
        visual: io["visual"].clone(),
        proprio: io["proprio"].clone(),
        goal: io.get("goal").cloned(),
    };
    let ours = policy.forward(&inputs, false).unwrap();
    let want = &io["chunk"];
    let scale = want
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let rel = max_abs_diff(&ours, want) / scale;
    eprintln!("bf16 policy vs PyTorch fp32: chunk max |Δ| / max |chunk| = {rel:e}");
    assert!(rel <= 1e-2, "bf16 chunk: max |Δ| / max |chunk| = {rel:e}");
    assert!(
        rel > 1e-6,
        "bf16 chunk equals fp32: the bf16 path did not run"
    );
}

#[test]
fn token_layout_is_frame_major_with_the_action_token_last() {
    let cfg = PolicyConfig::paper(GoalMode::TwoDExact);
    assert_eq!((cfg.tokens_per_frame(), cfg.block_size()), (17, 85));
    assert_eq!(PolicyConfig::paper(GoalMode::None).tokens_per_frame(), 16);
    let (policy, io) = reference_policy(GoalMode::TwoDExact, "2d-exact");
    let inputs = |visual: Tensor, goal: Option<Tensor>| PolicyInputs {
        visual,
        proprio: io["proprio"].clone(),
        goal,
    };
    let base = inputs(io["visual"].clone(), io.get("goal").cloned());
    assert_eq!(policy.tokens(&base).unwrap().dims(), &[3, 85, 256]);
    let a = policy.forward(&base, false).unwrap();
    // The current action token (last of 85) sees the oldest frame: change frame 0's slots.
    let oldest = io["visual"].narrow(1, 0, 1).unwrap();
    let rest = io["visual"].narrow(1, 1, 4).unwrap();
    let visual = Tensor::cat(&[&(oldest + 1.0).unwrap(), &rest], 1).unwrap();
    let b = policy
        .forward(&inputs(visual, io.get("goal").cloned()), false)
        .unwrap();
    let d = (&a - b)
        .unwrap()
        .abs()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(
        d > 0.0,
        "the oldest frame has no effect on the current action"
    );
    // A goal mode with a goal token needs the goal input.
    assert!(policy
        .forward(&inputs(io["visual"].clone(), None), false)
        .is_err());
}

#[test]
fn every_parameter_gets_a_gradient() {
    // Fused LayerNorm / softmax kernels in candle have no backward; the training path
    // (`train = true`, here without dropout) must not use them.
    let dev = Device::Cpu;
    let varmap = candle_nn::VarMap::new();
    let mut cfg = PolicyConfig::tiny(GoalMode::TwoDExact);
    cfg.visual_dim = 8;
    cfg.dropout = 0.0;
    let policy = Policy::new(&cfg, VarBuilder::from_varmap(&varmap, DType::F32, &dev)).unwrap();
    let x = PolicyInputs {
        visual: Tensor::randn(0f32, 1.0, (2, 5, 14, 8), &dev).unwrap(),
        proprio: Tensor::randn(0f32, 1.0, (2, 5, 7), &dev).unwrap(),
        goal: Some(Tensor::rand(0f32, 1.0, (2, 5, 4), &dev).unwrap()),
    };
    let target = Tensor::randn(0f32, 1.0, (2, 10, 8), &dev).unwrap();
    let loss = slotscope_core::policy::loss::bc_loss(
        &policy.forward(&x, true).unwrap(),
        &(target.abs().unwrap().clamp(0f32, 1f32).unwrap()),
    )
    .unwrap();
    let grads = loss.backward().unwrap();
    let data = varmap.data().lock().unwrap();
    let missing: Vec<&String> = data
        .iter()
        .filter(|(_, v)| grads.get(v.as_tensor()).is_none())
        .map(|(k, _)| k)
        .collect();
    assert!(missing.is_empty(), "no gradient for {missing:?}");
    assert!(data.len() > 20);
}

/// `DIR/features`: what `slotscope features` writes, for a synthetic task.
fn synthetic_features(dir: &Path) -> PathBuf {
    let feats = dir.join("features");
    std::fs::create_dir_all(&feats).unwrap();
    let dev = Device::Cpu;
    // 4 demos × 30 frames: joint targets = proprio + 0.1, gripper open for the first half;
    // the visual tokens carry the phase t/30, so both are learnable.
    for demo in 0..4u32 {
        let t = 30usize;
        let phase: Vec<f32> = (0..t)
            .flat_map(|i| std::iter::repeat(i as f32 / t as f32).take(2 * 8))
            .collect();
        let proprio: Vec<f32> = (0..t)
            .flat_map(|i| (0..7).map(move |j| ((i + j) as f32 * 0.05 + demo as f32 * 0.1).sin()))
            .collect();
        let actions: Vec<f32> = (0..t)
            .flat_map(|i| {
                let mut a: Vec<f32> = (0..7)
                    .map(|j| ((i + j) as f32 * 0.05 + demo as f32 * 0.1).sin() + 0.1)
                    .collect();
                a.push(if i < t / 2 { 1.0 } else { -1.0 });
                a
            })
            .collect();
        let mut m: HashMap<String, Tensor> = HashMap::new();
        m.insert(
            "tokens".into(),
            Tensor::from_vec(phase, (t, 2, 8), &dev).unwrap(),
        );
        m.insert(
            "proprio".into(),
            Tensor::from_vec(proprio, (t, 7), &dev).unwrap(),
        );
        m.insert(
            "actions".into(),
            Tensor::from_vec(actions, (t, 8), &dev).unwrap(),
        );
        m.insert(
            "goal_2d_exact".into(),
            Tensor::full(0.5f32, (t, 4), &dev).unwrap(),
        );
        candle_core::safetensors::save(&m, feats.join(format!("demo_{demo:05}.safetensors")))
            .unwrap();
    }
    // What `slotscope features` writes beside the shards.
    std::fs::write(
        feats.join("features.json"),
        r#"{"env": "PickCube-v1", "encoder": "synthetic", "weights": "", "demos": [{"seed": 0}, {"seed": 1}, {"seed": 2}, {"seed": 3}]}"#,
    )
    .unwrap();
    feats
}

#[test]
fn train_learns_a_synthetic_task_and_checkpoints_load() {
    let dir = scratch("train");
    let feats = synthetic_features(&dir);
    let dev = Device::Cpu;
    let out = dir.join("run");
    let o = run(&[
        "train",
        "--features",
        feats.to_str().unwrap(),
        "--goal",
        "2d-exact",
        "--config",
        "tiny",
        "--epochs",
        "40",
        "--save-every",
        "10",
        "--batch-size",
        "16",
        "--lr",
        "3e-3",
        "--dropout",
        "0",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let table = String::from_utf8_lossy(&o.stdout);
    let losses: Vec<f64> = table
        .lines()
        .filter_map(|l| {
            let cells: Vec<&str> = l
                .split(['│', '┆'])
                .map(str::trim)
                .filter(|c| !c.is_empty())
                .collect();
            (cells.len() == 2).then(|| cells[1].parse().ok()).flatten()
        })
        .collect();
    assert_eq!(losses.len(), 40, "{table}");
    let best_late = losses[35..].iter().copied().fold(f64::INFINITY, f64::min);
    assert!(
        best_late * 10.0 < losses[0],
        "the loss did not fall 10×: {} → {best_late}",
        losses[0]
    );
    let curve = std::fs::read_to_string(out.join("loss.csv")).unwrap();
    assert_eq!(curve.lines().count(), 41, "header + one line per epoch");
    for e in [10, 20, 30, 40] {
        assert!(out.join(format!("ckpt_{e:04}/model.safetensors")).is_file());
    }
    let (policy, cfg, norm) =
        slotscope::session::load_checkpoint(&out.join("ckpt_0040"), &dev).unwrap();
    assert_eq!((cfg.visual_tokens, cfg.visual_dim), (2, 8));
    let x = PolicyInputs {
        visual: Tensor::full(0.1f32, (1, 5, 2, 8), &dev).unwrap(),
        proprio: Tensor::zeros((1, 5, 7), DType::F32, &dev).unwrap(),
        goal: Some(Tensor::full(0.5f32, (1, 5, 4), &dev).unwrap()),
    };
    let chunk = policy.forward(&x, false).unwrap().squeeze(0).unwrap();
    let actions = slotscope_core::policy::normalize::decode_chunk(&chunk, &norm).unwrap();
    assert_eq!(actions.len(), 10);
    // Early in the episode (phase 0.1) the demos keep the gripper open.
    assert_eq!(actions[0][7], 1.0, "{actions:?}");

    // --device cuda on a CPU-only build: one line with the fix, nothing written.
    let elsewhere = dir.join("cuda-run");
    let o = run(&[
        "train",
        "--features",
        feats.to_str().unwrap(),
        "--config",
        "tiny",
        "--device",
        "cuda",
        "--out",
        elsewhere.to_str().unwrap(),
    ]);
    if !cfg!(feature = "cuda") {
        assert_eq!(o.status.code(), Some(1), "{}", text(&o));
        assert!(
            String::from_utf8_lossy(&o.stderr).contains("--features cuda"),
            "{}",
            text(&o)
        );
        assert!(
            !elsewhere.exists(),
            "a refused run wrote {}",
            elsewhere.display()
        );
    }

    // The same command again would overwrite the run: refused, with the fix.
    let mut args = vec![
        "train",
        "--features",
        feats.to_str().unwrap(),
        "--config",
        "tiny",
        "--epochs",
        "44",
        "--save-every",
        "2",
        "--batch-size",
        "16",
        "--lr",
        "3e-3",
        "--dropout",
        "0",
        "--out",
        out.to_str().unwrap(),
    ];
    let o = run(&args);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("pass --resume"),
        "{}",
        text(&o)
    );
    // A resume with another --lr would be another run: refused, the run's records untouched.
    let records = || ["run.json", "seeds.json"].map(|f| std::fs::read(out.join(f)).unwrap());
    let before = records();
    let mut other = args.clone();
    let lr = other.iter().position(|a| *a == "--lr").unwrap() + 1;
    other[lr] = "1e-3";
    other.push("--resume");
    let o = run(&other);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--lr 0.003"),
        "{}",
        text(&o)
    );
    assert_eq!(
        records(),
        before,
        "a refused resume rewrote run.json or seeds.json"
    );
    // --resume continues from epoch 40's weights and AdamW moments up to 44.
    args.push("--resume");
    let o = run(&args);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("resuming"),
        "{}",
        text(&o)
    );
    let curve = std::fs::read_to_string(out.join("loss.csv")).unwrap();
    assert_eq!(
        curve.lines().count(),
        45,
        "epochs 1–40 kept, 41–44 added:\n{curve}"
    );
    // Without dropout the run is deterministic: the resumed run ends exactly where an
    // uninterrupted 44-epoch run ends.
    let straight = dir.join("straight");
    let mut args2 = args.clone();
    args2.pop();
    let n = args2.len();
    args2[n - 1] = straight.to_str().unwrap();
    let o = run(&args2);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(
        std::fs::read_to_string(straight.join("loss.csv")).unwrap(),
        curve,
        "the resumed loss curve equals the uninterrupted one"
    );
    let a = candle_core::safetensors::load(out.join("ckpt_0044/model.safetensors"), &dev).unwrap();
    let b =
        candle_core::safetensors::load(straight.join("ckpt_0044/model.safetensors"), &dev).unwrap();
    for (k, v) in &a {
        assert_eq!(
            v.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            b[k].flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            "{k} differs after resuming"
        );
    }
    assert!(out.join("ckpt_0044/optimizer.safetensors").is_file());
    let trainer: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("ckpt_0044/trainer.json")).unwrap())
            .unwrap();
    assert_eq!(trainer["epoch"], 44);
    assert_eq!(
        trainer["optimizer_steps"],
        44 * 8,
        "120 samples / 16 = 8 steps per epoch"
    );
}

#[test]
fn training_with_dropout_repeats_from_its_seed_and_through_a_resume() {
    let dir = scratch("train-seeded");
    let feats = synthetic_features(&dir);
    let dev = Device::Cpu;
    // Dropout at 0.3 (every dropout site draws masks), 3 epochs of 8 steps.
    let train = |out: &str, epochs: &str, seed: &str, resume: bool| {
        let out = dir.join(out);
        let mut args = vec![
            "train",
            "--features",
            feats.to_str().unwrap(),
            "--config",
            "tiny",
            "--epochs",
            epochs,
            "--save-every",
            "1",
            "--batch-size",
            "16",
            "--lr",
            "3e-3",
            "--dropout",
            "0.3",
            "--seed",
            seed,
            "--out",
            out.to_str().unwrap(),
        ];
        if resume {
            args.push("--resume");
        }
        let o = run(&args);
        assert!(o.status.success(), "{}", text(&o));
        out
    };
    let weights = |run: &Path| -> Vec<(String, Vec<f32>)> {
        let mut w: Vec<_> =
            candle_core::safetensors::load(run.join("ckpt_0003/model.safetensors"), &dev)
                .unwrap()
                .into_iter()
                .map(|(k, v)| (k, v.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
                .collect();
        w.sort_by(|a, b| a.0.cmp(&b.0));
        w
    };
    let a = weights(&train("a", "3", "5", false));
    assert_eq!(
        weights(&train("b", "3", "5", false)),
        a,
        "one seed, one run"
    );
    // Stopped after epoch 2 and resumed: the masks of epoch 3 are the unbroken run's.
    train("c", "2", "5", false);
    assert_eq!(weights(&train("c", "3", "5", true)), a, "the resumed run");
    assert_ne!(
        weights(&train("d", "3", "6", false)),
        a,
        "another seed, another run"
    );
}

#[test]
fn each_frames_action_token_sees_only_earlier_frames() {
    let (policy, io) = reference_policy(GoalMode::TwoDExact, "2d-exact");
    let with_visual = |v: Tensor| PolicyInputs {
        visual: v,
        proprio: io["proprio"].clone(),
        goal: io.get("goal").cloned(),
    };
    let a = policy
        .action_token_outputs(&with_visual(io["visual"].clone()), false)
        .unwrap();
    // Change frame 2 only: action tokens of frames 0 and 1 must not move; frames 2–4 must.
    let v = &io["visual"];
    let changed = Tensor::cat(
        &[
            &v.narrow(1, 0, 2).unwrap(),
            &(v.narrow(1, 2, 1).unwrap() + 1.0).unwrap(),
            &v.narrow(1, 3, 2).unwrap(),
        ],
        1,
    )
    .unwrap();
    let b = policy
        .action_token_outputs(&with_visual(changed), false)
        .unwrap();
    let diff = |f: usize| {
        (a.narrow(1, f, 1).unwrap() - b.narrow(1, f, 1).unwrap())
            .unwrap()
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    assert_eq!(
        (diff(0), diff(1)),
        (0.0, 0.0),
        "earlier frames saw a later one"
    );
    assert!(diff(2) > 0.0 && diff(3) > 0.0 && diff(4) > 0.0);
}

#[test]
fn checkpoint_save_load_gives_identical_outputs() {
    let dev = Device::Cpu;
    let varmap = candle_nn::VarMap::new();
    let mut cfg = PolicyConfig::tiny(GoalMode::None);
    cfg.visual_dim = 8;
    let policy = Policy::new(&cfg, VarBuilder::from_varmap(&varmap, DType::F32, &dev)).unwrap();
    let norm = slotscope_core::policy::normalize::Normalization {
        action_joints: slotscope_core::policy::normalize::ZScore {
            mean: vec![0.1; 7],
            std: vec![0.5; 7],
        },
        proprio: slotscope_core::policy::normalize::ZScore {
            mean: vec![0.0; 7],
            std: vec![1.0; 7],
        },
        visual: None,
    };
    let dir = scratch("ckpt-roundtrip");
    slotscope::session::save_checkpoint(&dir.join("ckpt"), &varmap, &cfg, &norm).unwrap();
    let (loaded, cfg2, norm2) =
        slotscope::session::load_checkpoint(&dir.join("ckpt"), &dev).unwrap();
    assert_eq!((cfg2, norm2), (cfg, norm));
    let x = PolicyInputs {
        visual: Tensor::randn(0f32, 1.0, (2, 5, 14, 8), &dev).unwrap(),
        proprio: Tensor::randn(0f32, 1.0, (2, 5, 7), &dev).unwrap(),
        goal: None,
    };
    let (a, b) = (
        policy.forward(&x, false).unwrap(),
        loaded.forward(&x, false).unwrap(),
    );
    assert_eq!(
        a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        b.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    );
}
