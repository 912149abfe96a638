//! Fault injection for the crash tests (`tests/faults/`): `SLOTSCOPE_FAULT=NAME[@N]` makes
//! the process kill itself with SIGKILL the N-th time (default 1st) it passes the point
//! `NAME` — a deterministic `kill -9` at the worst instants of a long job (a shard written but
//! not yet renamed, a checkpoint half saved, an episode recorded but not yet marked done).
//! Unset, a point costs one atomic load.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::OnceLock;

fn wanted() -> Option<&'static (String, usize)> {
    static WANT: OnceLock<Option<(String, usize)>> = OnceLock::new();
    WANT.get_or_init(|| {
        let v = std::env::var("SLOTSCOPE_FAULT").ok()?;
        Some(match v.rsplit_once('@') {
            Some((name, n)) => (name.to_owned(), n.parse().unwrap_or(1)),
            None => (v, 1),
        })
    })
    .as_ref()
}

/// A point where a crash must lose nothing finished; see the module doc.
pub fn point(name: &str) {
    static HITS: AtomicUsize = AtomicUsize::new(0);
    let Some((want, n)) = wanted() else { return };
    if want == name && HITS.fetch_add(1, Ordering::SeqCst) + 1 == *n {
        eprintln!("fault injection: SIGKILL at {name}");
        // SAFETY: plain syscalls on our own pid.
        unsafe { libc::kill(libc::getpid(), libc::SIGKILL) };
    }
}
