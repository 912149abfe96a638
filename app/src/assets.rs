//! Where this binary's files are: the checkout (`assets/`, `sim_py/`, `tests/reference/`)
//! and the small models that ship in `assets/models/` (see its README, the model card).
//!
//! The checkout is found at run time: the path cargo bakes in (`CARGO_MANIFEST_DIR`) goes
//! stale when one target dir serves several checkouts (CI's clone, a moved tree), because
//! cargo does not rebuild a moved workspace.
//!
//! `SHA256SUMS` lists every bundled file; [`verify`] checks them before use, so a clone
//! without the files (e.g. a Git LFS pointer) fails with one line instead of a bad tensor.

use anyhow::{bail, Context, Result};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The checkout: `SLOTSCOPE_ROOT` if set, else the nearest one above the current directory,
/// else the one this binary was built from, else the nearest one above the binary.
pub fn root() -> &'static Path {
    static ROOT: OnceLock<PathBuf> = OnceLock::new();
    ROOT.get_or_init(find)
}

/// `rel` inside [`root`].
pub fn path(rel: &str) -> PathBuf {
    root().join(rel)
}

/// How a path is shown to users: relative to the checkout when inside it.
pub fn shown(p: &Path) -> String {
    let abs = std::fs::canonicalize(p).unwrap_or_else(|_| p.to_owned());
    abs.strip_prefix(root())
        .map_or_else(|_| p.display().to_string(), |r| r.display().to_string())
}

/// A path typed by a user: as given when it exists from here, else inside the checkout
/// (so the checkout-relative paths [`shown`] prints work from any folder).
pub fn resolve(p: &str) -> PathBuf {
    let given = PathBuf::from(p);
    if given.is_relative() && !given.exists() {
        root().join(given)
    } else {
        given
    }
}

fn find() -> PathBuf {
    let found = find_uncanonical();
    // `…/app/../assets` reads as `…/assets` in every message.
    std::fs::canonicalize(&found).unwrap_or(found)
}

fn find_uncanonical() -> PathBuf {
    let built = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    if let Some(dir) = std::env::var_os("SLOTSCOPE_ROOT") {
        return PathBuf::from(dir);
    }
    let above = |start: Option<PathBuf>| {
        start.and_then(|s| {
            s.ancestors()
                .find(|d| is_checkout(d))
                .map(Path::to_path_buf)
        })
    };
    above(std::env::current_dir().ok())
        .or_else(|| is_checkout(&built).then(|| built.clone()))
        .or_else(|| above(std::env::current_exe().ok()))
        // Nothing found: the build path, so a missing file names where it was looked for.
        .unwrap_or(built)
}

fn is_checkout(dir: &Path) -> bool {
    dir.join("assets/config/taxonomy.toml").is_file() && dir.join("sim_py/slotscope_sim").is_dir()
}

/// `assets/models` of this source tree.
pub fn models_dir() -> PathBuf {
    path("assets/models")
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

/// The weights an encoder takes when none are given: the bundled file for `spot-small`.
pub fn default_weights(kind: slotscope_core::encoders::EncoderKind) -> Option<PathBuf> {
    use slotscope_core::encoders::EncoderKind as K;
    match kind {
        K::SpotSmall | K::Global | K::Grid4x4 | K::Dense => Some(encoder_weights()),
        K::State => Some(PathBuf::new()), // no weights: the simulator's poses
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_checkout_holds_the_assets() {
        assert!(
            super::is_checkout(super::root()),
            "{}",
            super::root().display()
        );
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
