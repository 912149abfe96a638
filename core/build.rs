//! Links the system OpenBLAS (Debian `libopenblas-dev`) when the `openblas` feature is on.

fn main() {
    if std::env::var_os("CARGO_FEATURE_OPENBLAS").is_some() {
        println!("cargo:rustc-link-lib=dylib=openblas");
    }
}
