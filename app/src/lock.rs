//! One writer per output folder. `eval`, `train` and `demos` resume from what an earlier run
//! left in their `--out`; a second run there at the same time (a study restarted while the
//! first still runs) would take the first one's live files for torn ones, move its folders
//! and write over its results. Each holds an exclusive lock on `--out/.slotscope.lock` for
//! its life; the kernel drops it when the process dies, however it dies.

use anyhow::{bail, Context, Result};
use std::io::{Read, Seek, Write};
use std::path::Path;

/// Held while the folder is ours.
pub struct DirLock {
    _file: std::fs::File,
}

/// Locks `dir` (which exists) for this `slotscope {command}`, or says who holds it.
pub fn lock_dir(dir: &Path, command: &str) -> Result<DirLock> {
    let path = dir.join(".slotscope.lock");
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let mut holder = String::new();
            let _ = file.read_to_string(&mut holder);
            let holder = holder.trim();
            bail!(
                "{} is in use by another slotscope run ({}): wait for it to end or stop it{}, \
                 or choose another --out",
                dir.display(),
                if holder.is_empty() {
                    "pid unknown"
                } else {
                    holder
                },
                holder
                    .split_whitespace()
                    .nth(1)
                    .map(|pid| format!(" (`kill {pid}`)"))
                    .unwrap_or_default()
            );
        }
        Err(std::fs::TryLockError::Error(e)) => {
            return Err(e).with_context(|| format!("cannot lock {}", path.display()))
        }
    }
    // Who holds it, for the message above.
    file.set_len(0)?;
    file.rewind()?;
    write!(file, "pid {} ({command})", std::process::id())?;
    file.flush()?;
    Ok(DirLock { _file: file })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_on_a_folder_is_refused_and_names_the_holder() {
        let d = std::env::temp_dir().join(format!("slotscope-lock-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let held = lock_dir(&d, "eval").unwrap();
        let e = lock_dir(&d, "eval").err().expect("refused").to_string();
        let pid = std::process::id().to_string();
        assert!(e.contains(&format!("pid {pid} (eval)")), "{e}");
        assert!(e.contains(&format!("`kill {pid}`")), "{e}");
        drop(held);
        let _again = lock_dir(&d, "train").expect("free once dropped");
        let _ = std::fs::remove_dir_all(&d);
    }
}
