//! Child processes of this binary (a study's stages, eval's `--workers`): they die with their
//! parent. A parent killed with SIGKILL (a session's end, `kill -9`) cannot stop them itself,
//! and an orphan would go on using the cores and writing into a folder that the next run
//! resumes from. Every long job is crash-safe, so SIGKILL is what they get.

use std::process::Command;

/// Makes the child that `cmd` starts receive SIGKILL when this process ends.
pub fn dies_with_parent(cmd: &mut Command) -> &mut Command {
    use std::os::unix::process::CommandExt;
    let parent = std::process::id() as libc::pid_t;
    // SAFETY: prctl, getppid and kill are async-signal-safe, and nothing here allocates.
    unsafe {
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL, 0, 0, 0) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The parent died before the prctl: nothing would send the signal.
            if libc::getppid() != parent {
                libc::kill(libc::getpid(), libc::SIGKILL);
            }
            Ok(())
        })
    }
}

/// Passes a stop on to a running child (SIGTERM: it ends as on its own Ctrl-C). A SIGTERM
/// sent to this process alone (`kill`, a scheduler) does not reach its children.
pub fn terminate(child: &std::process::Child) {
    // SAFETY: kill(2) on our own child's pid; callers have seen `try_wait` say it runs, so
    // it is not reaped and the pid is still its.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
}
