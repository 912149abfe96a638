//! The thread team: MKL's OpenMP threads (GNU libgomp), on which our own passes between
//! products run too, and [`Disjoint`], the one way threads here share a buffer.

#[cfg(feature = "mkl")]
use crate::cpu::mkl::{init, MKL_Get_Max_Threads};
#[cfg(feature = "mkl")]
use std::ffi::c_void;
use std::ops::Range;
#[cfg(feature = "mkl")]
use std::sync::OnceLock;

/// A buffer the team's threads share: each phase (between two barriers) writes disjoint
/// pieces of it, or only reads it — what a `&mut` per thread cannot say when the pieces
/// interleave (column blocks of attention heads, row ranges of several buffers).
pub struct Disjoint<T>(*mut T, usize);

// SAFETY: access goes through the unsafe methods below, whose callers keep writes disjoint
// within a phase and the phases apart with barriers.
unsafe impl<T: Send> Sync for Disjoint<T> {}

impl<T> Disjoint<T> {
    pub fn new(v: &mut [T]) -> Self {
        Disjoint(v.as_mut_ptr(), v.len())
    }

    pub fn len(&self) -> usize {
        self.1
    }

    /// # Safety
    /// No other thread touches `range` during this phase, and the buffer outlives it.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn get(&self, range: Range<usize>) -> &mut [T] {
        assert!(range.start <= range.end && range.end <= self.1);
        std::slice::from_raw_parts_mut(self.0.add(range.start), range.len())
    }

    /// # Safety
    /// No thread writes `range` during this phase.
    pub unsafe fn read(&self, range: Range<usize>) -> &[T] {
        assert!(range.start <= range.end && range.end <= self.1);
        std::slice::from_raw_parts(self.0.add(range.start), range.len())
    }
}

impl<T: Copy> Disjoint<T> {
    /// `src`'s rows of `width` values at `at`, `at + ld`, `at + 2·ld`, ….
    ///
    /// # Safety
    /// No other thread writes those values during the call, and the buffer outlives it.
    pub unsafe fn put(&self, at: usize, ld: usize, src: &[T], width: usize) {
        let rows = src.len() / width;
        assert!(rows == 0 || at + (rows - 1) * ld + width <= self.1);
        for (i, row) in src.chunks_exact(width).enumerate() {
            std::ptr::copy_nonoverlapping(row.as_ptr(), self.0.add(at + i * ld), width);
        }
    }
}

#[cfg(feature = "mkl")]
/// GNU OpenMP's entry points, looked up in the libgomp that MKL's GNU threading layer runs on
/// (`dlopen` finds the loaded copy). Not linked: a linked libgomp starts before `main` and
/// would miss the spin setting (`GOMP_SPINCOUNT`) that the binary sets first.
struct Gomp {
    parallel: GompParallel,
    barrier: unsafe extern "C" fn(),
    thread_num: OmpGetter,
    num_threads: OmpGetter,
}

#[cfg(feature = "mkl")]
type GompParallel = unsafe extern "C" fn(extern "C" fn(*mut c_void), *mut c_void, u32, u32);
#[cfg(feature = "mkl")]
type OmpGetter = unsafe extern "C" fn() -> i32;

#[cfg(feature = "mkl")]
fn gomp() -> Option<&'static Gomp> {
    static GOMP: OnceLock<Option<Gomp>> = OnceLock::new();
    GOMP.get_or_init(|| {
        // SAFETY: dlopen/dlsym on a C library by name; each symbol is cast to the signature
        // libgomp declares for it (GOMP_parallel since GOMP_4.0).
        unsafe {
            let lib = libc::dlopen(c"libgomp.so.1".as_ptr(), libc::RTLD_NOW);
            if lib.is_null() {
                return None;
            }
            let sym = |name: &std::ffi::CStr| {
                let p = libc::dlsym(lib, name.as_ptr());
                (!p.is_null()).then_some(p)
            };
            Some(Gomp {
                parallel: std::mem::transmute::<*mut c_void, GompParallel>(sym(c"GOMP_parallel")?),
                barrier: std::mem::transmute::<*mut c_void, unsafe extern "C" fn()>(sym(
                    c"GOMP_barrier",
                )?),
                thread_num: std::mem::transmute::<*mut c_void, OmpGetter>(sym(
                    c"omp_get_thread_num",
                )?),
                num_threads: std::mem::transmute::<*mut c_void, OmpGetter>(sym(
                    c"omp_get_num_threads",
                )?),
            })
        }
    })
    .as_ref()
}

#[cfg(feature = "mkl")]
/// `f(range, chunks)` over `rows` rows of each buffer in `outs` (a buffer's rows are its
/// length / `rows` long), split in contiguous ranges over the threads of MKL's OpenMP team
/// (the calling thread takes the first): the passes between products (LayerNorm, bias +
/// GELU, softmax, attention heads) on the threads that run the products, which are still
/// spinning from the last one — no second pool, no wake-up. MKL called inside runs on its
/// calling thread. Serial when the work is small, MKL runs one thread, or MKL is on another
/// OpenMP than GNU's.
pub fn rows_in_parallel<const N: usize, F>(rows: usize, outs: [&mut [f32]; N], f: F)
where
    F: Fn(std::ops::Range<usize>, [&mut [f32]; N]) + Sync,
{
    if rows == 0 {
        return f(0..0, outs);
    }
    assert!(outs.iter().all(|o| o.len() % rows == 0));
    let values: usize = outs.iter().map(|o| o.len()).sum();
    // Under ~4k values a thread, a fork costs more than the pass it splits.
    let threads = team_size().min(rows).min(values / 4096).max(1);
    if threads == 1 {
        return f(0..rows, outs);
    }
    let bufs = &outs.map(|o| (o.len() / rows, Disjoint::new(o)));
    on_team(threads, |i, n| {
        let range = rows * i / n..rows * (i + 1) / n;
        // SAFETY: each thread's rows are disjoint.
        let chunks = std::array::from_fn(|b| {
            let (row, buf) = &bufs[b];
            unsafe { buf.get(range.start * row..range.end * row) }
        });
        f(range, chunks)
    });
}

#[cfg(feature = "mkl")]
/// The threads [`on_team`] runs on: MKL's, where MKL runs on GNU OpenMP; else 1.
pub fn team_size() -> usize {
    match init().then(gomp).flatten() {
        // SAFETY: a plain getter.
        Some(_) => unsafe { MKL_Get_Max_Threads() }.max(1) as usize,
        None => 1,
    }
}

#[cfg(feature = "mkl")]
/// `f(i, n)` on each thread `i` of `n` (≤ `threads`; the caller is thread 0) of MKL's OpenMP
/// team, which may call [`barrier`] between phases: one fork for work that would otherwise
/// fork once per pass. MKL called inside runs on its calling thread. Without the team,
/// `f(0, 1)` on the caller.
pub fn on_team<F: Fn(usize, usize) + Sync>(threads: usize, f: F) {
    let Some(gomp) = init().then(gomp).flatten().filter(|_| threads > 1) else {
        return f(0, 1);
    };
    struct Job<'a, F> {
        gomp: &'static Gomp,
        f: &'a F,
    }
    extern "C" fn run<F: Fn(usize, usize) + Sync>(data: *mut c_void) {
        // SAFETY: `data` is the `Job` below, alive until GOMP_parallel returns.
        let job = unsafe { &*(data as *const Job<F>) };
        // SAFETY: plain getters inside the region.
        let (i, n) = unsafe { ((job.gomp.thread_num)(), (job.gomp.num_threads)()) };
        // A panic must not unwind into C.
        let ok = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            (job.f)(i as usize, n as usize)
        }));
        if ok.is_err() {
            std::process::abort();
        }
    }
    let job = Job { gomp, f: &f };
    // SAFETY: `run` reads `job` only during the call, which joins every thread.
    unsafe {
        (gomp.parallel)(
            run::<F>,
            &job as *const Job<F> as *mut c_void,
            threads as u32,
            0,
        )
    };
}

#[cfg(feature = "mkl")]
/// Waits for every thread of the [`on_team`] region it is called in (nothing outside one).
pub fn barrier() {
    if let Some(gomp) = init().then(gomp).flatten() {
        // SAFETY: GOMP_barrier outside a region is a team of one: it returns at once.
        unsafe { (gomp.barrier)() }
    }
}

/// `f(rows, chunk)` over ranges of `out`'s `row`-long rows: on MKL's threads with the `mkl`
/// feature ([`rows_in_parallel`]), else in one call.
pub fn par_rows<F>(out: &mut [f32], row: usize, f: F)
where
    F: Fn(std::ops::Range<usize>, &mut [f32]) + Sync,
{
    let rows = out.len() / row;
    #[cfg(feature = "mkl")]
    rows_in_parallel(rows, [out], |r, [o]| f(r, o));
    #[cfg(not(feature = "mkl"))]
    f(0..rows, out);
}

#[cfg(feature = "mkl")]
#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_in_parallel_hands_every_row_to_one_thread() {
        // 101 rows over however many threads MKL runs (uneven ranges), two buffers.
        let (rows, wa, wb) = (101, 256, 3); // enough values to split
        let mut a = vec![0f32; rows * wa];
        let mut b = vec![0f32; rows * wb];
        let calls = std::sync::atomic::AtomicUsize::new(0);
        rows_in_parallel(rows, [&mut a, &mut b], |range, [a, b]| {
            calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            assert_eq!((a.len(), b.len()), (range.len() * wa, range.len() * wb));
            for (i, r) in range.enumerate() {
                a[i * wa..(i + 1) * wa]
                    .iter_mut()
                    .for_each(|v| *v += r as f32);
                b[i * wb..(i + 1) * wb].iter_mut().for_each(|v| *v += 1.0);
            }
        });
        for r in 0..rows {
            assert!(
                a[r * wa..(r + 1) * wa].iter().all(|v| *v == r as f32),
                "row {r}"
            );
            assert!(b[r * wb..(r + 1) * wb].iter().all(|v| *v == 1.0), "row {r}");
        }
        let threads = unsafe { MKL_Get_Max_Threads() } as usize;
        let expect = if gomp().is_some() {
            threads.min(rows)
        } else {
            1
        };
        assert_eq!(calls.into_inner(), expect.max(1));
    }

    #[test]
    fn a_team_barrier_orders_its_phases() {
        use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
        // Three threads (more than this machine's cores, if it must): each writes its slot,
        // waits, then must see every other thread's write; 50 rounds to give a race a chance.
        let slots: Vec<AtomicUsize> = (0..3).map(|_| AtomicUsize::new(0)).collect();
        let seen = AtomicUsize::new(0);
        on_team(3, |i, n| {
            for round in 1..=50 {
                slots[i].store(round, Relaxed);
                barrier();
                if (0..n).all(|j| slots[j].load(Relaxed) >= round) {
                    seen.fetch_add(1, Relaxed);
                }
                barrier();
            }
        });
        let threads = if gomp().is_some() { 3 } else { 1 };
        assert_eq!(seen.into_inner(), 50 * threads);
    }
}
