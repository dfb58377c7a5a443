//! Rejection log lines, rate-limited per reason: a client that sends a thousand bad rollouts a
//! second gets [`PER_WINDOW`] warnings per [`WINDOW`] and a count of the rest, not a thousand
//! lines a second. Every rejection is still counted in `Status.rejected`; only the log is
//! thinned.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Log lines per reason per window.
pub const PER_WINDOW: u32 = 5;

/// The window's length.
pub const WINDOW: Duration = Duration::from_secs(10);

/// The per-reason windows.
#[derive(Debug, Default)]
pub struct RejectLog {
    windows: Mutex<HashMap<&'static str, Window>>,
}

#[derive(Debug, Clone, Copy)]
struct Window {
    start: Instant,
    logged: u32,
    /// Suppressed since the last line that was logged.
    suppressed: u64,
}

impl RejectLog {
    /// Whether a rejection for `reason` at `now` is logged: `Some(n)` with the number of
    /// rejections for the same reason that were suppressed since the last one logged, or `None`
    /// when this one is suppressed (and counted for the next line).
    pub fn admit(&self, reason: &'static str, now: Instant) -> Option<u64> {
        let mut windows = self.windows.lock().unwrap_or_else(|p| p.into_inner());
        let w = windows.entry(reason).or_insert(Window { start: now, logged: 0, suppressed: 0 });
        if now.saturating_duration_since(w.start) >= WINDOW {
            w.start = now;
            w.logged = 0;
        }
        if w.logged < PER_WINDOW {
            w.logged += 1;
            Some(std::mem::take(&mut w.suppressed))
        } else {
            w.suppressed += 1;
            None
        }
    }

    /// [`RejectLog::admit`] now.
    pub fn admit_now(&self, reason: &'static str) -> Option<u64> {
        self.admit(reason, Instant::now())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn five_lines_per_reason_per_window_and_the_rest_counted() {
        let log = RejectLog::default();
        let t0 = Instant::now();
        let first: Vec<_> =
            (0..1000).map(|i| log.admit("malformed", t0 + Duration::from_millis(i))).collect();
        assert_eq!(first.iter().filter(|a| a.is_some()).count(), PER_WINDOW as usize);
        assert!(first[..PER_WINDOW as usize].iter().all(|a| *a == Some(0)));
        // Another reason has its own window.
        assert_eq!(log.admit("stale", t0 + Duration::from_millis(5)), Some(0));
        // The next window's first line says how many were suppressed.
        assert_eq!(
            log.admit("malformed", t0 + WINDOW + Duration::from_secs(1)),
            Some(1000 - PER_WINDOW as u64)
        );
        assert_eq!(log.admit("malformed", t0 + WINDOW + Duration::from_secs(2)), Some(0));
    }
}
