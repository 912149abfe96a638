//! Links the BLAS behind the encoders' and the policy's dense layers.
//!
//! `mkl` (default): Intel MKL's `libmkl_rt.so.3` from the `mkl` wheel that `scripts/setup.sh`
//! installs into the venv (`$SLOTSCOPE_VENV/lib`, or `SLOTSCOPE_MKL_LIB`); its folder goes
//! into the rpath, here for core's tests and, through `DEP_MKL_RT_LIB_DIR`, in `app/build.rs`.
//! `openblas`: the system OpenBLAS (Debian `libopenblas-dev`).

use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-env-changed=SLOTSCOPE_MKL_LIB");
    println!("cargo:rerun-if-env-changed=SLOTSCOPE_VENV");
    if std::env::var_os("CARGO_FEATURE_MKL").is_some() {
        let dir = match std::env::var_os("SLOTSCOPE_MKL_LIB") {
            Some(d) => PathBuf::from(d),
            None => match std::env::var_os("SLOTSCOPE_VENV") {
                Some(v) => PathBuf::from(v).join("lib"),
                None => PathBuf::from(std::env::var("HOME").unwrap_or_default())
                    .join(".cache/slotscope/venv/lib"),
            },
        };
        if !dir.join("libmkl_rt.so.3").is_file() {
            panic!(
                "slotscope-core: no Intel MKL at {}/libmkl_rt.so.3: run `bash scripts/setup.sh` \
                 (it pip-installs mkl into the venv), point SLOTSCOPE_MKL_LIB at MKL's lib folder, \
                 or build with `--no-default-features --features openblas`",
                dir.display()
            );
        }
        println!(
            "cargo:rerun-if-changed={}",
            dir.join("libmkl_rt.so.3").display()
        );
        println!("cargo:rustc-link-search=native={}", dir.display());
        println!("cargo:rustc-link-lib=dylib:+verbatim=libmkl_rt.so.3");
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.display());
        println!("cargo:lib_dir={}", dir.display());
    } else if std::env::var_os("CARGO_FEATURE_OPENBLAS").is_some() {
        println!("cargo:rustc-link-lib=dylib=openblas");
    }
}
