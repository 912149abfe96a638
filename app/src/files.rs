//! Output files that never lose what was there: a result is written under a temporary name
//! beside its target and renamed over it only when complete, so a crash, a full disk or a
//! failed run leaves the old file intact. Links and special files are respected: a symlinked
//! output is written through to its target (the link stays), and a device or FIFO
//! (`/dev/null`, `/dev/full`) is written in place instead of being replaced by a regular file.

use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

/// Where the bytes for `path` really go: a symlink's final target, else the path itself.
fn resolved(path: &Path) -> PathBuf {
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.file_type().is_symlink() => std::fs::canonicalize(path).unwrap_or_else(|_| {
            // A dangling link: write its target's path.
            std::fs::read_link(path)
                .map(|t| path.parent().unwrap_or(Path::new(".")).join(t))
                .unwrap_or_else(|_| path.to_owned())
        }),
        _ => path.to_owned(),
    }
}

/// Writes `path` through `write(tmp)`, which creates the file it is given; see the module doc.
/// The bytes are on disk (fsync) before the rename makes them the result, and the rename is
/// on disk before this returns: a progress marker written after it never points at data a
/// power cut could still take.
pub fn write_atomic(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let target = resolved(path);
    if let Ok(m) = std::fs::metadata(&target) {
        if !m.is_file() && !m.is_dir() {
            // A device or FIFO: there is nothing to keep, and renaming would replace it.
            return write(&target).with_context(|| format!("cannot write {}", path.display()));
        }
    }
    remove_stale_partials(&target);
    let tmp = partial(&target);
    let result = write(&tmp).and_then(|()| {
        std::fs::File::open(&tmp)
            .and_then(|f| f.sync_all())
            .with_context(|| format!("cannot flush {} to disk", tmp.display()))?;
        crate::fault::point("files:before-rename");
        std::fs::rename(&tmp, &target)
            .with_context(|| format!("cannot move {} to {}", tmp.display(), target.display()))?;
        sync_parent(&target);
        Ok(())
    });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.with_context(|| format!("cannot write {}", path.display()))
}

/// Writes the folder `path` (a checkpoint) through `write(tmp)`, which fills the empty folder
/// it is given; the folder appears under its name only complete. One already there (the same
/// epoch of a run being redone) is replaced.
pub fn write_dir_atomic(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    remove_stale_partials(path);
    let tmp = partial(path);
    let result = std::fs::create_dir_all(&tmp)
        .with_context(|| format!("cannot create {}", tmp.display()))
        .and_then(|()| write(&tmp))
        .and_then(|()| {
            crate::fault::point("files:before-dir-rename");
            let old = path.with_file_name(format!(
                ".{}.old-{}",
                path.file_name().unwrap_or_default().to_string_lossy(),
                std::process::id()
            ));
            let had = std::fs::rename(path, &old).is_ok();
            std::fs::rename(&tmp, path)
                .with_context(|| format!("cannot move {} to {}", tmp.display(), path.display()))?;
            if had {
                let _ = std::fs::remove_dir_all(&old);
            }
            sync_parent(path);
            Ok(())
        });
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result.with_context(|| format!("cannot write {}", path.display()))
}

/// `.NAME.partial-PID` beside `target`.
fn partial(target: &Path) -> PathBuf {
    let name = target
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    target.with_file_name(format!(".{name}.partial-{}", std::process::id()))
}

/// Removes what killed runs left of `target` (`.NAME.partial-PID` of a process that is gone).
fn remove_stale_partials(target: &Path) {
    let (Some(dir), Some(name)) = (target.parent(), target.file_name()) else {
        return;
    };
    let dir = if dir.as_os_str().is_empty() {
        Path::new(".")
    } else {
        dir
    };
    let prefix = format!(".{}.partial-", name.to_string_lossy());
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let n = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = n.strip_prefix(&prefix).and_then(|p| p.parse::<i32>().ok()) else {
            continue;
        };
        // SAFETY: signal 0 only asks whether the process exists.
        let alive = unsafe { libc::kill(pid, 0) } == 0;
        if !alive || pid == std::process::id() as i32 {
            let p = e.path();
            let _ = std::fs::remove_file(&p).or_else(|_| std::fs::remove_dir_all(&p));
        }
    }
}

/// Makes a rename in `path`'s folder durable (best effort: not every file system can).
fn sync_parent(path: &Path) {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

/// An output written over time (a `.rrd` that grows episode by episode): the bytes go to
/// [`Staged::path`], a temporary name beside the target, until [`Staged::promote`] renames it
/// over the target — so a run that fails before its first result leaves the old file intact.
/// A device or FIFO is written in place; a symlink is written through to its target.
pub struct Staged {
    write_to: PathBuf,
    target: PathBuf,
    promoted: std::sync::atomic::AtomicBool,
}

impl Staged {
    pub fn new(path: &Path) -> Staged {
        let target = resolved(path);
        let special = std::fs::metadata(&target).is_ok_and(|m| !m.is_file() && !m.is_dir());
        let write_to = if special {
            target.clone()
        } else {
            remove_stale_partials(&target);
            partial(&target)
        };
        Staged {
            promoted: (write_to == target).into(),
            write_to,
            target,
        }
    }

    /// Where the bytes go now.
    pub fn path(&self) -> &Path {
        &self.write_to
    }

    /// Moves the output to its target (once; later calls do nothing). An open writer keeps
    /// writing to the same file, now under the target's name.
    pub fn promote(&self) -> Result<()> {
        use std::sync::atomic::Ordering;
        if !self.promoted.swap(true, Ordering::SeqCst) {
            std::fs::rename(&self.write_to, &self.target).with_context(|| {
                format!(
                    "cannot move {} to {}",
                    self.write_to.display(),
                    self.target.display()
                )
            })?;
        }
        Ok(())
    }
}

impl Drop for Staged {
    /// An output never promoted (nothing finished) is removed: the old file stays as it was.
    fn drop(&mut self) {
        if !*self.promoted.get_mut() {
            let _ = std::fs::remove_file(&self.write_to);
        }
    }
}

/// Bytes free (for this user) on the file system holding `path`, if it can be asked.
pub fn free_bytes(path: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let c = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: a valid C string and a zeroed out-parameter of the right type.
    (unsafe { libc::statvfs(c.as_ptr(), &mut st) } == 0)
        .then(|| st.f_bavail as u64 * st.f_frsize as u64)
}

/// Whether the file system holding `path` has no space left (what a writer thread that only
/// says "shut down prematurely" most often means).
pub fn disk_full(path: &Path) -> bool {
    free_bytes(path) == Some(0)
}

/// [`write_atomic`] for bytes in memory.
pub fn write_bytes(path: &Path, bytes: impl AsRef<[u8]>) -> Result<()> {
    write_atomic(path, |tmp| Ok(std::fs::write(tmp, bytes.as_ref())?))
}

/// Fails early (before slow work) when `path` could not be written, without touching it:
/// its folder must exist and take a new file.
pub fn check_writable(path: &Path) -> Result<()> {
    let target = resolved(path);
    if let Ok(m) = std::fs::metadata(&target) {
        if m.is_dir() {
            anyhow::bail!("{} is a folder, not a file", path.display());
        }
        if !m.is_file() {
            return Ok(()); // a device or FIFO: written in place
        }
    }
    let dir = match target.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_owned(),
        _ => PathBuf::from("."),
    };
    let probe = dir.join(format!(".slotscope-probe-{}", std::process::id()));
    std::fs::write(&probe, b"").with_context(|| {
        format!(
            "cannot write {} (its folder {} takes no new file)",
            path.display(),
            dir.display()
        )
    })?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("slotscope-files-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_failed_write_keeps_the_old_file_and_leaves_no_temporary() {
        let d = dir("fail");
        let p = d.join("out.bin");
        std::fs::write(&p, b"old results").unwrap();
        let err = write_atomic(&p, |tmp| {
            std::fs::write(tmp, b"half")?;
            anyhow::bail!("disk full")
        });
        assert!(err.is_err());
        assert_eq!(std::fs::read(&p).unwrap(), b"old results");
        assert_eq!(
            std::fs::read_dir(&d).unwrap().count(),
            1,
            "a temporary was left"
        );
        write_bytes(&p, b"new").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"new");
    }

    #[test]
    fn a_symlink_is_written_through_and_stays_a_link() {
        let d = dir("link");
        let (target, link) = (d.join("target.bin"), d.join("link.bin"));
        std::fs::write(&target, b"old").unwrap();
        std::os::unix::fs::symlink(&target, &link).unwrap();
        check_writable(&link).unwrap();
        assert_eq!(
            std::fs::read(&target).unwrap(),
            b"old",
            "the check truncated the target"
        );
        write_bytes(&link, b"new").unwrap();
        assert!(std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink());
        assert_eq!(std::fs::read(&target).unwrap(), b"new");
    }

    #[test]
    fn a_fifo_is_written_in_place_not_replaced() {
        use std::os::unix::fs::FileTypeExt;
        let d = dir("fifo");
        let fifo = d.join("pipe");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let reader = {
            let fifo = fifo.clone();
            std::thread::spawn(move || std::fs::read(&fifo).unwrap())
        };
        check_writable(&fifo).unwrap();
        write_bytes(&fifo, b"through the pipe").unwrap();
        assert_eq!(reader.join().unwrap(), b"through the pipe");
        let m = std::fs::symlink_metadata(&fifo).unwrap();
        assert!(
            m.file_type().is_fifo(),
            "the FIFO was replaced by a regular file"
        );
    }
}
