//! The embedded interpreter: finding the venv, starting Python, and turning Python
//! exceptions into Rust errors that carry the traceback.

use anyhow::{anyhow, bail, Context, Result};
use pyo3::prelude::*;
use pyo3::types::PyList;
use std::path::PathBuf;
use std::sync::OnceLock;

/// The one command that builds the venv, named in every set-up error.
pub const SETUP_HINT: &str = "run `bash scripts/setup.sh` from the repository root";

/// The venv slotscope uses: `$SLOTSCOPE_VENV`, else `~/.cache/slotscope/venv`.
pub fn venv_dir() -> PathBuf {
    if let Some(v) = std::env::var_os("SLOTSCOPE_VENV") {
        return PathBuf::from(v);
    }
    let home = std::env::var_os("HOME")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/root"));
    home.join(".cache/slotscope/venv")
}

/// The venv's Rerun viewer (rerun-sdk 0.36.3): the native binary itself, not the
/// `bin/rerun` Python wrapper, so that stopping the process we started stops the viewer
/// (the wrapper leaves its child running). `bin/rerun` when the layout is unexpected.
pub fn rerun_exe() -> PathBuf {
    let venv = venv_dir();
    site_packages(&venv)
        .map(|sp| sp.join("rerun_sdk/rerun_cli/rerun"))
        .ok()
        .filter(|p| p.is_file())
        .unwrap_or_else(|| venv.join("bin/rerun"))
}

fn site_packages(venv: &std::path::Path) -> Result<PathBuf> {
    let lib = venv.join("lib");
    let entries = std::fs::read_dir(&lib).with_context(|| {
        format!(
            "Python venv not found at {} (set SLOTSCOPE_VENV or {SETUP_HINT})",
            venv.display()
        )
    })?;
    for e in entries.flatten() {
        let sp = e.path().join("site-packages");
        if e.file_name().to_string_lossy().starts_with("python3") && sp.is_dir() {
            return Ok(sp);
        }
    }
    bail!(
        "{} has no lib/python3.*/site-packages: the venv is broken; {SETUP_HINT}",
        venv.display()
    )
}

static READY: OnceLock<std::result::Result<(), String>> = OnceLock::new();

/// Starts Python once per process with the venv's packages importable, so the user never
/// activates anything. Signal handlers stay with Rust (Ctrl-C is ours).
pub fn init() -> Result<()> {
    READY
        .get_or_init(|| init_once().map_err(|e| format!("{e:#}")))
        .clone()
        .map_err(|e| anyhow!(e))
}

fn init_once() -> Result<()> {
    let venv = venv_dir();
    if !venv.join("pyvenv.cfg").is_file() {
        bail!(
            "Python venv not found at {} (set SLOTSCOPE_VENV or {SETUP_HINT})",
            venv.display()
        );
    }
    let site = site_packages(&venv)?;
    Python::initialize();
    Python::attach(|py| -> Result<()> {
        let info = py.version_info();
        let version = (info.major, info.minor);
        let want = site
            .parent()
            .and_then(|p| p.file_name())
            .map(|n| n.to_string_lossy().into_owned());
        let have = format!("python{}.{}", version.0, version.1);
        if want.as_deref() != Some(have.as_str()) {
            bail!(
                "the venv at {} is for {}, but slotscope was built against {have}; {SETUP_HINT}",
                venv.display(),
                want.unwrap_or_default()
            );
        }
        let site_mod = py.import("site").map_err(|e| py_error(py, e))?;
        // addsitedir also runs the .pth files, which is how the editable sim_py is found.
        site_mod
            .call_method1("addsitedir", (site.to_string_lossy().as_ref(),))
            .map_err(|e| py_error(py, e))?;
        // Put the venv first so its packages win over any system ones.
        let sys = py.import("sys").map_err(|e| py_error(py, e))?;
        let path = sys
            .getattr("path")?
            .cast_into::<PyList>()
            .map_err(|e| anyhow!("{e}"))?;
        path.insert(0, site.to_string_lossy().as_ref())?;
        // The binary drives the sim_py of the checkout it runs from, whichever checkout
        // the venv's editable install points at.
        let own = crate::assets::path("sim_py");
        if own.join("slotscope_sim/__init__.py").is_file() {
            path.insert(0, own.to_string_lossy().as_ref())?;
        }
        sys.setattr(
            "executable",
            venv.join("bin/python").to_string_lossy().as_ref(),
        )?;
        for (module, what) in [
            ("mani_skill", "ManiSkill"),
            ("slotscope_sim", "the slotscope_sim package"),
        ] {
            if let Err(e) = py.import(module) {
                if e.is_instance_of::<pyo3::exceptions::PyModuleNotFoundError>(py) {
                    bail!(
                        "{what} is not installed in the venv at {}; {SETUP_HINT}",
                        venv.display()
                    );
                }
                return Err(py_error(py, e));
            }
        }
        Ok(())
    })
}

/// A Python exception as a Rust error: the exception line first, then the full traceback.
pub fn py_error(py: Python<'_>, err: PyErr) -> anyhow::Error {
    let summary = err.value(py).to_string();
    let kind = err
        .get_type(py)
        .name()
        .map(|n| n.to_string())
        .unwrap_or_else(|_| "Exception".into());
    let traceback = (|| -> PyResult<String> {
        let tb = py.import("traceback")?;
        // The traceback lives in the PyErr, not (yet) on the exception object.
        let lines = tb.call_method1(
            "format_exception",
            (err.get_type(py), err.value(py), err.traceback(py)),
        )?;
        let joined: String = lines.extract::<Vec<String>>()?.concat();
        Ok(joined)
    })()
    .unwrap_or_else(|_| String::from("(no traceback available)"));
    let hint = render_hint(&summary);
    anyhow!("Python raised {kind}: {summary}{hint}\n{traceback}")
}

/// Extra advice for errors whose fix is a system package.
fn render_hint(message: &str) -> String {
    if message.contains("physical device") || message.contains("Vulkan") || message.contains("vk::")
    {
        "\nhint: no usable Vulkan device; install Mesa lavapipe: \
         `apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1` (scripts/setup.sh does this)"
            .into()
    } else {
        String::new()
    }
}

/// `result.map_err(|e| py_error(py, e))` as a method.
pub trait PyResultExt<T> {
    fn py(self, py: Python<'_>) -> Result<T>;
}

impl<T> PyResultExt<T> for PyResult<T> {
    fn py(self, py: Python<'_>) -> Result<T> {
        self.map_err(|e| py_error(py, e))
    }
}
