//! The one logging set-up of herd's binaries: `tracing` to stderr, filtered by `RUST_LOG`
//! (default `info`), as text or as one JSON object per line (`HERD_LOG_FORMAT=json`, or
//! `herd --log-format json`), for log collectors; coloured only where stderr is a terminal.

use std::str::FromStr;

/// The environment variable that chooses the format (`text` or `json`); `herd train`'s children
/// inherit it.
pub const LOG_FORMAT_ENV: &str = "HERD_LOG_FORMAT";

/// How log lines are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LogFormat {
    /// Human-readable lines (tracing's default format).
    #[default]
    Text,
    /// One JSON object per line: `timestamp`, `level`, `target`, `fields` (with `message`).
    Json,
}

impl LogFormat {
    /// Its name: `text` or `json`.
    pub fn name(self) -> &'static str {
        match self {
            LogFormat::Text => "text",
            LogFormat::Json => "json",
        }
    }
}

impl FromStr for LogFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "text" | "" => Ok(LogFormat::Text),
            "json" => Ok(LogFormat::Json),
            other => Err(format!("log format {other:?}: expected \"text\" or \"json\"")),
        }
    }
}

/// Installs the subscriber in the format `$HERD_LOG_FORMAT` names (text when unset; an unknown
/// value is reported once and text used). A second call does nothing.
pub fn init() {
    let (format, bad) = match std::env::var(LOG_FORMAT_ENV) {
        Ok(v) => match v.parse() {
            Ok(f) => (f, None),
            Err(e) => (LogFormat::Text, Some(e)),
        },
        Err(_) => (LogFormat::Text, None),
    };
    init_with(format);
    if let Some(e) = bad {
        tracing::warn!("{LOG_FORMAT_ENV}: {e}; writing text");
    }
}

/// Installs the subscriber in `format` (a second call does nothing).
pub fn init_with(format: LogFormat) {
    let filter = || tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    // Colours only on a terminal (and not under NO_COLOR): a log file or a collector gets
    // plain text, with no escape sequences in it.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr()) && std::env::var_os("NO_COLOR").is_none();
    let builder = tracing_subscriber::fmt().with_writer(std::io::stderr).with_ansi(ansi);
    let _ = match format {
        LogFormat::Text => builder.with_env_filter(filter()).try_init(),
        LogFormat::Json => builder.json().with_env_filter(filter()).try_init(),
    };
}
