//! The small models that ship in `assets/models/` (see its README, the model card): the
//! `spot-small` encoder and a PickCube-v1 policy trained on its features, so `record`,
//! `eval` and `gui` show real slots and a real policy with nothing downloaded.
//!
//! `SHA256SUMS` lists every bundled file; [`verify`] checks them before use, so a clone
//! without the files (e.g. a Git LFS pointer) fails with one line instead of a bad tensor.

use anyhow::{bail, Context, Result};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// `assets/models` of this source tree.
pub fn models_dir() -> PathBuf {
    crate::checkout::path("assets/models")
}

/// The bundled encoder's weights (SPOT naming, `spot-small` structure).
pub fn encoder_weights() -> PathBuf {
    models_dir().join("spot-small/encoder.safetensors")
}

/// The bundled PickCube-v1 policy checkpoint (a `train` checkpoint folder).
pub fn policy_checkpoint() -> PathBuf {
    models_dir().join("pickcube-policy/ckpt")
}

/// Checks every file of `SHA256SUMS` (`<hex>  <path relative to assets/models>`).
pub fn verify() -> Result<Vec<(PathBuf, String)>> {
    verify_in(&models_dir())
}

/// [`verify`] for a copy of `assets/models` at `dir`.
pub fn verify_in(dir: &Path) -> Result<Vec<(PathBuf, String)>> {
    let sums = dir.join("SHA256SUMS");
    let text = std::fs::read_to_string(&sums).with_context(|| {
        format!(
            "cannot read {}: the bundled models are missing from this checkout",
            sums.display()
        )
    })?;
    let mut checked = Vec::new();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let Some((want, name)) = line.split_once("  ") else {
            bail!(
                "{}: bad line {line:?} (expected `<sha256>  <file>`)",
                sums.display()
            );
        };
        let path = dir.join(name.trim());
        let got = sha256_file(&path)?;
        if got != want.trim() {
            bail!(
                "{}: checksum mismatch (got {got}, {} says {want}); restore it with `git checkout -- assets/models`",
                path.display(),
                sums.display()
            );
        }
        checked.push((path, got));
    }
    Ok(checked)
}

pub fn sha256_file(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).with_context(|| {
        format!(
            "cannot read the bundled file {} (restore it with `git checkout -- assets/models`)",
            path.display()
        )
    })?;
    Ok(format!("{:x}", Sha256::digest(&bytes)))
}

/// `record`'s policy when none is given: the bundled one where it was trained (PickCube-v1,
/// checked first), else the motion planner.
pub fn default_policy(env: crate::sim::EnvId) -> Result<crate::cli::PolicySource> {
    Ok(match env {
        crate::sim::EnvId::PickCube => {
            verify()?;
            crate::cli::PolicySource::Checkpoint(policy_checkpoint())
        }
        crate::sim::EnvId::StackCube => crate::cli::PolicySource::Expert,
    })
}

/// The weights an encoder takes when none are given: the bundled file for `spot-small`.
pub fn default_weights(kind: slotscope_core::encoders::EncoderKind) -> Option<PathBuf> {
    use slotscope_core::encoders::EncoderKind as K;
    match kind {
        K::SpotSmall => Some(encoder_weights()),
        K::State => Some(PathBuf::new()), // no weights: the simulator's poses
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use slotscope_core::encoders::{Encoder, EncoderKind};

    #[test]
    fn bundled_files_pass_their_checksums_and_load() {
        let files = verify().unwrap();
        assert!(files.len() >= 5, "{files:?}");
        let bytes: u64 = files.iter().map(|(p, _)| p.metadata().unwrap().len()).sum();
        assert!(
            bytes <= 25 << 20,
            "the bundled models take {bytes} bytes, over 25 MiB"
        );
        let enc = Encoder::load(
            EncoderKind::SpotSmall,
            &encoder_weights(),
            &candle_core::Device::Cpu,
        )
        .unwrap();
        assert_eq!(enc.kind(), EncoderKind::SpotSmall);
        let ckpt = crate::rollout::CheckpointInfo::open(&policy_checkpoint()).unwrap();
        assert_eq!(ckpt.encoder_kind().unwrap(), EncoderKind::SpotSmall);
        assert_eq!(ckpt.run.goal, slotscope_core::policy::GoalMode::TwoDExact);
        assert_eq!(
            std::fs::canonicalize(&ckpt.run.encoder_weights).unwrap(),
            std::fs::canonicalize(encoder_weights()).unwrap(),
            "the bundled policy's features were made with the bundled encoder"
        );
        assert!(ckpt.training_seeds.len() >= 500);
        assert!(ckpt.training_seeds.iter().all(|&s| s < 10_000));
        crate::train::load_checkpoint(&ckpt.dir, &candle_core::Device::Cpu).unwrap();
    }

    #[test]
    fn a_changed_byte_fails_the_checksum() {
        let copy = std::env::temp_dir().join("slotscope-bundled-copy");
        let _ = std::fs::remove_dir_all(&copy);
        std::fs::create_dir_all(copy.join("spot-small")).unwrap();
        std::fs::copy(models_dir().join("SHA256SUMS"), copy.join("SHA256SUMS")).unwrap();
        for (path, _) in verify().unwrap() {
            let rel = path.strip_prefix(models_dir()).unwrap();
            std::fs::create_dir_all(copy.join(rel).parent().unwrap()).unwrap();
            std::fs::copy(&path, copy.join(rel)).unwrap();
        }
        verify_in(&copy).unwrap();
        let w = copy.join("spot-small/encoder.safetensors");
        let mut bytes = std::fs::read(&w).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 1;
        std::fs::write(&w, bytes).unwrap();
        let err = verify_in(&copy).unwrap_err().to_string();
        assert!(
            err.contains("checksum mismatch") && err.contains("git checkout"),
            "{err}"
        );
    }
}
