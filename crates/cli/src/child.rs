//! The one child-process supervisor of the `herd` tool: `herd train`'s learner and actors and
//! `herd bench learning`'s `herd train` runs. Dropping a [`Children`] sends SIGTERM to every
//! child still running (the roles write a final checkpoint or finish cleanly on it), waits up
//! to [`Children::GRACE`] for all of them together, then SIGKILLs what is left, so no child
//! outlives the command, whatever ends it (an error, a panic, an interrupt).

use std::process::{Child, Command, ExitStatus};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};

/// Children that are stopped together when dropped.
#[derive(Debug, Default)]
pub(crate) struct Children {
    /// The children and whether each leads its own process group (signalled as a group).
    procs: Vec<(Child, bool)>,
}

impl Children {
    /// How long the children get to exit after SIGTERM before SIGKILL.
    pub(crate) const GRACE: Duration = Duration::from_secs(10);

    /// Starts `cmd` as a child. With `own_group`, the child leads a new process group and is
    /// signalled with everything it started (a terminal's Ctrl-C then does not reach it: see
    /// [`InterruptGuard`]); otherwise it shares this process's group.
    pub(crate) fn spawn(&mut self, cmd: &mut Command, own_group: bool, what: &str) -> Result<&mut Child> {
        if own_group {
            use std::os::unix::process::CommandExt;
            cmd.process_group(0);
        }
        let child = cmd.spawn().with_context(|| format!("starting {what}"))?;
        self.procs.push((child, own_group));
        let last = self.procs.len() - 1;
        Ok(&mut self.procs[last].0)
    }

    /// The `i`-th child started.
    pub(crate) fn get(&mut self, i: usize) -> &mut Child {
        &mut self.procs[i].0
    }

    /// Waits for child `i` to exit, polling for an interrupt of this process
    /// ([`InterruptGuard`]), which is an error.
    pub(crate) fn wait_interruptible(&mut self, i: usize) -> Result<ExitStatus> {
        loop {
            if let Some(status) = self.procs[i].0.try_wait()? {
                return Ok(status);
            }
            if interrupted() {
                bail!("interrupted");
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

fn signal(child: &Child, group: bool, sig: libc::c_int) {
    let pid = child.id() as libc::pid_t;
    // SAFETY: kill(2) on our child (or the group it leads: its pgid is its pid); at worst it
    // already exited and the call fails with ESRCH.
    unsafe { libc::kill(if group { -pid } else { pid }, sig) };
}

impl Drop for Children {
    fn drop(&mut self) {
        for (c, group) in &mut self.procs {
            if let Ok(None) = c.try_wait() {
                signal(c, *group, libc::SIGTERM);
            }
        }
        let deadline = Instant::now() + Self::GRACE;
        for (c, group) in &mut self.procs {
            while Instant::now() < deadline {
                if let Ok(Some(_)) = c.try_wait() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            if let Ok(None) = c.try_wait() {
                signal(c, *group, libc::SIGKILL);
            }
            let _ = c.wait();
        }
    }
}

/// Set by SIGINT / SIGTERM while an [`InterruptGuard`] is alive.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_sig: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// Whether SIGINT or SIGTERM arrived while an [`InterruptGuard`] is alive.
pub(crate) fn interrupted() -> bool {
    INTERRUPTED.load(Ordering::SeqCst)
}

/// Routes SIGINT and SIGTERM to a flag that [`Children::wait_interruptible`] polls while
/// alive (children in their own process group do not see a terminal's Ctrl-C, so this process
/// must stop them); restores the old handlers on drop.
#[derive(Debug)]
pub(crate) struct InterruptGuard {
    previous: [(libc::c_int, libc::sighandler_t); 2],
}

impl InterruptGuard {
    /// Installs the handlers.
    pub(crate) fn install() -> Self {
        INTERRUPTED.store(false, Ordering::SeqCst);
        let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
        // SAFETY: `on_signal` only stores to an atomic, which is async-signal-safe.
        let previous = [libc::SIGINT, libc::SIGTERM].map(|sig| (sig, unsafe { libc::signal(sig, handler) }));
        Self { previous }
    }
}

impl Drop for InterruptGuard {
    fn drop(&mut self) {
        for (sig, old) in self.previous {
            // SAFETY: reinstalls the handler that was there before `install`.
            unsafe { libc::signal(sig, old) };
        }
    }
}
