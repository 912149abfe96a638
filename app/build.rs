//! Bakes two library folders into the binary's rpath: the build interpreter's, so the dynamic
//! loader picks the libpython pyo3 was built against and not another copy on the system, and
//! Intel MKL's (core's `mkl` feature, `DEP_MKL_RT_LIB_DIR` from core/build.rs).

fn main() {
    let config = pyo3_build_config::get();
    if let Some(dir) = config.lib_dir() {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
    if let Ok(dir) = std::env::var("DEP_MKL_RT_LIB_DIR") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");
}
