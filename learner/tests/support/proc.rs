//! Processes as the tests see them through `/proc`, and a process held stopped: shared by
//! the test files that signal their children (`#[path = "support/proc.rs"] mod proc;`;
//! each uses a part of it).
#![allow(dead_code)]

use std::fs;

/// Fields of `/proc/PID/stat` after the command name (which may hold spaces): the
/// state letter first, then the parent's pid, ….
pub(crate) fn stat_fields(pid: u32) -> Option<Vec<String>> {
    let stat = fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let (_, rest) = stat.rsplit_once(')')?;
    Some(rest.split_whitespace().map(str::to_owned).collect())
}

/// The first child process of `parent` for which `pick(pid)` holds.
pub(crate) fn child_of(parent: u32, pick: impl Fn(u32) -> bool) -> Option<u32> {
    fs::read_dir("/proc")
        .ok()?
        .flatten()
        .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
        .find(|pid| {
            stat_fields(*pid)
                .and_then(|f| f.get(1)?.parse::<u32>().ok())
                .is_some_and(|ppid| ppid == parent)
                && pick(*pid)
        })
}

/// A process stopped with SIGSTOP, continued when this is dropped (a failed assertion
/// included).
pub(crate) struct Paused(u32);

impl Paused {
    pub(crate) fn new(pid: u32) -> Self {
        // SAFETY: signalling a process this test's child started.
        unsafe { libc::kill(pid as libc::pid_t, libc::SIGSTOP) };
        Self(pid)
    }

    /// SIGKILLs the stopped process (nothing to continue then).
    pub(crate) fn kill(self) {
        // SAFETY: as in `new`.
        unsafe { libc::kill(self.0 as libc::pid_t, libc::SIGKILL) };
        std::mem::forget(self);
    }
}

impl Drop for Paused {
    fn drop(&mut self) {
        // SAFETY: as in `new`.
        unsafe { libc::kill(self.0 as libc::pid_t, libc::SIGCONT) };
    }
}
