//! Bakes the build interpreter's library folder into the binary's rpath, so the dynamic
//! loader picks the libpython pyo3 was built against and not another copy on the system.

fn main() {
    let config = pyo3_build_config::get();
    if let Some(dir) = config.lib_dir() {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");
}
