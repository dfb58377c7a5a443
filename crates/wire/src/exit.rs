//! How herd's binaries end on an error: one line on stderr, `error: ` and the error with its
//! causes (`: `-joined), and exit status 1 — never the `Debug` form that `main` returning an
//! error prints, which with `RUST_BACKTRACE=1` (as many Rust users have it set) follows every
//! config mistake with a stack backtrace. A bug panics and keeps Rust's report.

use std::error::Error;

/// The error and its chain of sources, as one line.
pub fn error_line(e: &(dyn Error + 'static)) -> String {
    let mut line = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        let text = s.to_string();
        // thiserror's `#[error("…: {0}")]` already prints the source: do not repeat it.
        if !line.contains(&text) {
            line.push_str(": ");
            line.push_str(&text);
        }
        source = s.source();
    }
    line
}

/// Prints `error: …` and exits with status 1 when `result` is an error.
pub fn exit_on_error<E: Error + 'static>(result: Result<(), E>) {
    if let Err(e) = result {
        eprintln!("error: {}", error_line(&e));
        std::process::exit(1);
    }
}
