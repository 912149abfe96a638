//! The CPU beneath the layers: the BLAS products, MKL's extras (packed and bf16 weights),
//! the thread team the passes between products run on, the vectorised kernels of those
//! passes, and the long-window training attention's own products (`tiles`). Plain `f32`
//! slices in and out; `nn` wraps them in tensors.

#[cfg(any(feature = "mkl", feature = "openblas"))]
pub(crate) mod blas;
pub(crate) mod kernels;
#[cfg(feature = "mkl")]
pub(crate) mod mkl;
pub(crate) mod team;
#[cfg(any(feature = "mkl", feature = "openblas"))]
pub(crate) mod tiles;

use candle_core::{Result, Tensor};

/// Runs `f` on the values of a contiguous f32 CPU tensor.
pub fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    use candle_core::Storage;
    if !t.is_contiguous() {
        candle_core::bail!("with_f32: a non-contiguous tensor {:?}", t.dims());
    }
    let (st, l) = t.storage_and_layout();
    let Storage::Cpu(st) = &*st else {
        candle_core::bail!("with_f32: not a CPU tensor")
    };
    let v = &st.as_slice::<f32>()?[l.start_offset()..l.start_offset() + t.elem_count()];
    f(v)
}
