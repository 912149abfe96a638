//! Encoder parity: `slotscope encode` against PyTorch references on the same images.
//!
//! `tests/reference/encoders.py` builds timm's `vit_base_patch16_224.dino` (random weights
//! from a fixed seed, the release's key names) in the official DINO `.pth`, timm
//! safetensors and Hugging Face layouts, and a SPOT checkpoint in the official format, then
//! computes every encoder's outputs in PyTorch fp32. Tolerances: tokens max |Δ| ≤ 1e-4,
//! masks ≤ 1e-5, per-patch argmax identical except where PyTorch's top two are within 1e-6.

mod support;

use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use support::*;

const TOKENS_TOL: f32 = 1e-4;
const MASKS_TOL: f32 = 1e-5;
const TIE: f32 = 1e-6;
/// `--precision bf16` against PyTorch fp32 (see the test).
const BF16_TOKENS_REL: f32 = 1e-2;
const BF16_MASKS_TOL: f32 = 1e-2;
const BF16_ARGMAX_AGREEMENT: f64 = 0.98;

/// The fixtures, generated once per test run.
fn fixtures() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| generate_reference("encoders.py", "encoders"))
}

fn load(path: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn encode(encoder: &str, weights: &str, name: &str) -> HashMap<String, Tensor> {
    encode_with(encoder, weights, name, &[])
}

fn encode_with(
    encoder: &str,
    weights: &str,
    name: &str,
    extra: &[&str],
) -> HashMap<String, Tensor> {
    let dir = fixtures();
    let out = dir.join(format!("{name}.safetensors"));
    let (w, a, b) = (dir.join(weights), dir.join("a.png"), dir.join("b.png"));
    let mut args = vec![
        "encode",
        "--encoder",
        encoder,
        "--weights",
        w.to_str().unwrap(),
        "--image",
        a.to_str().unwrap(),
        "--image",
        b.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let o = run(&args);
    assert!(o.status.success(), "{}", text(&o));
    load(&out)
}

/// `slotscope encode` on one image, for the error cases.
fn encode_one(encoder: &str, weights: &str) -> std::process::Output {
    let dir = fixtures();
    let out = dir.join(format!("one-{encoder}.safetensors"));
    let (w, a) = (dir.join(weights), dir.join("a.png"));
    run(&[
        "encode",
        "--encoder",
        encoder,
        "--weights",
        w.to_str().unwrap(),
        "--image",
        a.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ])
}

/// Each patch's best slot, `[B, 196, 7]` masks → flat.
fn slot_argmax(masks: &Tensor) -> Vec<u32> {
    masks
        .argmax(2)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<u32>()
        .unwrap()
}

fn reference() -> HashMap<String, Tensor> {
    load(&fixtures().join("reference.safetensors"))
}

fn check_dino(encoder: &str, weights: &str) {
    let got = encode(
        encoder,
        weights,
        &format!("{encoder}-{}", weights.replace('/', "_")),
    );
    let refs = reference();
    let d = max_abs_diff(&got["tokens"], &refs[&format!("{encoder}.tokens")]);
    assert!(
        d <= TOKENS_TOL,
        "{encoder} from {weights}: tokens max |Δ| = {d:e}"
    );
    let d = max_abs_diff(&got["attention"], &refs[&format!("{encoder}.attention")]);
    assert!(
        d <= MASKS_TOL,
        "{encoder} from {weights}: CLS attention max |Δ| = {d:e}"
    );
    assert!(!got.contains_key("masks"));
}

#[test]
fn dino_cls_from_the_official_pth() {
    check_dino("dino-cls", "dino_official.pth");
}

#[test]
fn dino_cls_from_timm_safetensors() {
    check_dino("dino-cls", "timm.safetensors");
}

#[test]
fn dino_4x4_from_hugging_face_naming() {
    check_dino("dino-4x4", "hf/model.safetensors");
}

#[test]
fn dino_dense_from_the_official_pth() {
    check_dino("dino-dense", "dino_official.pth");
}

#[test]
fn dino_baseline_from_a_spot_checkpoints_second_encoder() {
    // second_encoder.* is the stock DINO the fixtures' SPOT was fine-tuned from.
    check_dino("dino-cls", "checkpoint.pt.tar");
}

#[test]
fn spot_matches_the_pytorch_reference() {
    let got = encode("spot", "checkpoint.pt.tar", "spot");
    let refs = reference();
    let d = max_abs_diff(&got["tokens"], &refs["spot.tokens"]);
    assert!(d <= TOKENS_TOL, "slots max |Δ| = {d:e}");
    let d = max_abs_diff(&got["masks"], &refs["spot.masks"]);
    assert!(d <= MASKS_TOL, "masks max |Δ| = {d:e}");
    assert_eq!(got["tokens"].dims(), &[2, 7, 256]);
    // Rows of the masks are softmaxes over the slots.
    let sums = got["masks"]
        .sum(2)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-5));
    // Per-patch argmax identical except exact ties.
    let (ours, theirs) = (slot_argmax(&got["masks"]), slot_argmax(&refs["spot.masks"]));
    let margin = refs["spot.argmax_margin"]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let disagreements = (0..ours.len())
        .filter(|&i| ours[i] != theirs[i] && margin[i] > TIE)
        .count();
    assert_eq!(
        disagreements, 0,
        "argmax differs on {disagreements} non-tied patches"
    );
    let counts = got["patch_counts"]
        .to_dtype(DType::U32)
        .unwrap()
        .to_vec2::<u32>()
        .unwrap();
    for row in &counts {
        assert_eq!(row.iter().sum::<u32>(), 196);
    }
    let ref_counts = refs["spot.patch_counts"]
        .to_dtype(DType::U32)
        .unwrap()
        .to_vec2::<u32>()
        .unwrap();
    if margin.iter().all(|m| *m > TIE) {
        assert_eq!(counts, ref_counts);
    }
}

/// The bf16 path (the ViT's dense layers in bf16 with f32 accumulation on AMX, everything
/// else fp32, as PyTorch's bf16 autocast) against PyTorch fp32. bf16 keeps 8 significant
/// bits (relative rounding 2^-9 ≈ 2e-3 per operand), compounded over 12 blocks; the bounds
/// are relative to the reference's largest magnitude.
#[test]
fn spot_in_bf16_stays_within_bf16_tolerance_of_pytorch_fp32() {
    let got = encode_with(
        "spot",
        "checkpoint.pt.tar",
        "spot-bf16",
        &["--precision", "bf16"],
    );
    let refs = reference();
    let (tokens, want) = (&got["tokens"], &refs["spot.tokens"]);
    let zero = want.zeros_like().unwrap();
    let rel = max_abs_diff(tokens, want) / max_abs_diff(want, &zero);
    let masks = max_abs_diff(&got["masks"], &refs["spot.masks"]);
    let (ours, theirs) = (slot_argmax(&got["masks"]), slot_argmax(&refs["spot.masks"]));
    let agree = ours.iter().zip(&theirs).filter(|(a, b)| a == b).count() as f64 / ours.len() as f64;
    eprintln!("bf16 vs fp32: slots max |Δ| / max |ref| = {rel:.2e}, masks max |Δ| = {masks:.2e}, argmax agreement {agree:.4}");
    assert!(
        rel <= BF16_TOKENS_REL,
        "slots max |Δ| / max |ref| = {rel:e}"
    );
    assert!(masks <= BF16_MASKS_TOL, "masks max |Δ| = {masks:e}");
    assert!(
        agree >= BF16_ARGMAX_AGREEMENT,
        "per-patch argmax agrees on {agree:.4}"
    );
    // And it is not the fp32 path in disguise.
    let fp32 = encode("spot", "checkpoint.pt.tar", "spot");
    assert!(max_abs_diff(tokens, &fp32["tokens"]) > 0.0);
}

#[test]
fn a_wrong_file_names_missing_and_mismatched_keys_and_the_format() {
    let o = encode_one("dino-dense", "dino_broken.safetensors");
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    let line = err
        .lines()
        .find(|l| l.starts_with("error:"))
        .unwrap_or_default()
        .to_owned();
    for want in [
        "1 missing",
        "blocks.3.mlp.fc1.bias",
        "1 shape mismatch",
        "pos_embed",
        "[1, 50, 768]",
        "safetensors",
        "DINO/timm naming",
    ] {
        assert!(line.contains(want), "{want:?} not in {line:?}");
    }
    assert!(
        !err.contains("backtrace") && !err.contains("   0: "),
        "the error must be one line: {err}"
    );
}

#[test]
fn a_spot_checkpoint_loads_without_bool_buffer_noise_or_backtraces() {
    // The official SPOT checkpoint holds bool buffers (attention masks) candle's .pth
    // reader cannot read: it prints a line (and, under RUST_BACKTRACE, a backtrace) for each.
    let dir = fixtures();
    let o = bin()
        .env("RUST_BACKTRACE", "1")
        .args(["encode", "--encoder", "spot", "--weights"])
        .arg(dir.join("checkpoint.pt.tar"))
        .arg("--image")
        .arg(dir.join("a.png"))
        .arg("--out")
        .arg(dir.join("quiet.safetensors"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !err.contains("skipping") && !err.contains("BoolStorage"),
        "{err}"
    );
    assert!(!err.contains("   0: "), "a backtrace was printed: {err}");
    // An error under RUST_BACKTRACE=1 is one line too.
    let o = bin()
        .env("RUST_BACKTRACE", "1")
        .args(["encode", "--encoder", "spot", "--weights"])
        .arg(dir.join("dino_official.pth"))
        .arg("--image")
        .arg(dir.join("a.png"))
        .arg("--out")
        .arg(dir.join("quiet2.safetensors"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
}

#[test]
fn spot_refuses_stock_dino_weights() {
    let o = encode_one("spot", "timm.safetensors");
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("needs a SPOT checkpoint"), "{err}");
}

#[test]
fn other_image_sizes_are_resized_and_cropped() {
    let dir = fixtures();
    // 448×300 → short side 224 (336×224) → centre crop 224² starting at x = 56.
    // Red left of x = 84 (x = 63 once resized): the crop keeps 7 red columns, then blue.
    let img = image::RgbImage::from_fn(448, 300, |x, _| {
        if x < 84 {
            image::Rgb([255, 0, 0])
        } else {
            image::Rgb([0, 0, 255])
        }
    });
    let path = dir.join("wide.png");
    img.save(&path).unwrap();
    let pixels = slotscope::tokens::load_image(&path).unwrap();
    assert_eq!(pixels.len(), 224 * 224 * 3);
    let px = |x: usize, y: usize| &pixels[(y * 224 + x) * 3..(y * 224 + x) * 3 + 3];
    assert!(
        px(2, 100)[0] > 200 && px(2, 100)[2] < 50,
        "column 2 should be red: {:?}",
        px(2, 100)
    );
    assert!(
        px(12, 100)[2] > 200 && px(12, 100)[0] < 50,
        "column 12 should be blue: {:?}",
        px(12, 100)
    );
    assert!(px(223, 0)[2] > 200);
}

/// The bundled small encoder against its PyTorch reference (timm's VisionTransformer at the
/// small size + the same slot attention), on the bundled weights themselves.
#[test]
fn spot_small_matches_pytorch_on_the_bundled_weights() {
    let dir = generate_reference("small.py", "small");
    let weights = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../assets/models/spot-small/encoder.safetensors");
    let out = dir.join("ours.safetensors");
    let o = run(&[
        "encode",
        "--encoder",
        "spot-small",
        "--weights",
        weights.to_str().unwrap(),
        "--image",
        dir.join("a.png").to_str().unwrap(),
        "--image",
        dir.join("b.png").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let (got, refs) = (load(&out), load(&dir.join("small.safetensors")));
    assert_eq!(got["tokens"].dims(), &[2, 7, 64]);
    let d = max_abs_diff(&got["tokens"], &refs["tokens"]);
    assert!(d <= TOKENS_TOL, "slots: max |Δ| = {d}");
    let d = max_abs_diff(&got["masks"], &refs["masks"]);
    assert!(d <= MASKS_TOL, "masks: max |Δ| = {d}");

    // The study's tokenizations of the same frozen ViT: `dense` is the patch tokens slot
    // attention reads, `global` their mean, `grid-4x4` torch's adaptive_avg_pool2d of them.
    for (kind, key, shape) in [
        ("dense", "patches", [2, 196, 96]),
        ("global", "global", [2, 1, 96]),
        ("grid-4x4", "grid_4x4", [2, 16, 96]),
    ] {
        let out = dir.join(format!("ours-{kind}.safetensors"));
        let o = run(&[
            "encode",
            "--encoder",
            kind,
            "--weights",
            weights.to_str().unwrap(),
            "--image",
            dir.join("a.png").to_str().unwrap(),
            "--image",
            dir.join("b.png").to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{kind}: {}", text(&o));
        let got = load(&out);
        assert_eq!(got["tokens"].dims(), &shape, "{kind}");
        assert!(!got.contains_key("masks"), "{kind} has no slots");
        let d = max_abs_diff(&got["tokens"], &refs[key]);
        assert!(d <= TOKENS_TOL, "{kind}: max |Δ| = {d} against PyTorch");
    }
}
