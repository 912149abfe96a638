//! The slotscope checkout whose `assets/`, `sim_py/` and `tests/reference/` this binary uses.
//!
//! Found at run time: the path cargo bakes in (`CARGO_MANIFEST_DIR`) goes stale when one
//! target dir serves several checkouts (CI's clone, a moved tree), because cargo does not
//! rebuild a moved workspace.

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

fn find() -> PathBuf {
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

#[cfg(test)]
mod tests {
    #[test]
    fn the_checkout_holds_the_assets() {
        assert!(
            super::is_checkout(super::root()),
            "{}",
            super::root().display()
        );
    }
}
