//! Shutdown on SIGTERM or SIGINT, shared by both roles.

/// SIGTERM and SIGINT, listened for from the moment this is made: a signal that arrives
/// before anything awaits [`Shutdown::recv`] is kept for it, not lost to the default action
/// (which would end the process without its final checkpoint). Make it before announcing
/// that the process is ready. Needs a Tokio runtime.
#[derive(Debug)]
pub struct Shutdown {
    #[cfg(unix)]
    signals: Option<(tokio::signal::unix::Signal, tokio::signal::unix::Signal)>,
}

impl Shutdown {
    /// Starts listening.
    pub fn listen() -> Self {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            let signals = match (signal(SignalKind::terminate()), signal(SignalKind::interrupt())) {
                (Ok(term), Ok(int)) => Some((term, int)),
                (term, int) => {
                    let e = term.err().or(int.err()).map(|e| e.to_string()).unwrap_or_default();
                    tracing::warn!(
                        "cannot listen for SIGTERM/SIGINT ({e}): only Ctrl-C stops this process cleanly"
                    );
                    None
                }
            };
            Self { signals }
        }
        #[cfg(not(unix))]
        Self {}
    }

    /// Resolves on SIGTERM or SIGINT (Ctrl-C elsewhere).
    pub async fn recv(self) {
        #[cfg(unix)]
        if let Some((mut term, mut int)) = self.signals {
            tokio::select! { _ = term.recv() => {}, _ = int.recv() => {} }
            return;
        }
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// Resolves on SIGTERM or SIGINT (Ctrl-C elsewhere), listening from its first poll.
pub async fn shutdown_signal() {
    Shutdown::listen().recv().await
}
