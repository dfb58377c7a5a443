//! The one logging set-up of herd's binaries: `tracing` to stderr, filtered by `RUST_LOG`
//! (default `info`).

/// Installs the subscriber (a second call does nothing).
pub fn init() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}
