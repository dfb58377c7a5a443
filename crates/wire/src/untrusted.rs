//! Text that came from a client, made safe to log and to echo: every string a peer supplies
//! (a run id, a hostname, a build string, an environment id, a tensor's shape) goes through
//! here before it reaches a log line or a status message, so that no client can write a forged
//! log line (a newline, an escape sequence) or make the learner write or send megabytes (a
//! 200 kB run id, a 200 000-dimension shape).

use std::fmt::Write as _;

/// At most this many characters of a client's string are kept.
pub const MAX_CHARS: usize = 64;

/// At most this many dimensions of a client's shape are written.
pub const MAX_DIMS: usize = 8;

/// The longest status message the learner sends, bytes (longer ones are cut at a character
/// boundary, with `…` at the end).
pub const MAX_STATUS_BYTES: usize = 1024;

/// `s` as a quoted string that is safe to log and echo: at most [`MAX_CHARS`] characters,
/// control characters (newlines, escapes, …) and quotes escaped as Rust's `{:?}` writes them,
/// and, when cut, how long it was: `"abc…" (200000 bytes)`.
pub fn quoted(s: &str) -> String {
    let mut out = String::with_capacity(MAX_CHARS + 16);
    out.push('"');
    let mut kept = 0usize;
    for c in s.chars() {
        if kept == MAX_CHARS {
            out.push('…');
            break;
        }
        kept += 1;
        if c.is_control() || c == '"' || c == '\\' || is_format_or_separator(c) {
            for e in c.escape_debug() {
                out.push(e);
            }
            // `escape_debug` leaves some format characters as they are; those get `\u{…}`.
            if !out.ends_with(|e: char| e.is_ascii()) {
                out.pop();
                let _ = write!(out, "\\u{{{:x}}}", c as u32);
            }
        } else {
            out.push(c);
        }
    }
    out.push('"');
    if kept == MAX_CHARS && s.chars().nth(MAX_CHARS).is_some() {
        let _ = write!(out, " ({} bytes)", s.len());
    }
    out
}

/// Characters that are not control characters but can still rewrite what a terminal or a log
/// viewer shows (bidirectional overrides, zero-width characters, line and paragraph
/// separators).
fn is_format_or_separator(c: char) -> bool {
    matches!(c as u32, 0x200B..=0x200F | 0x2028..=0x202E | 0x2060..=0x206F | 0xFEFF)
}

/// A client's shape as `[a, b, c]`, at most [`MAX_DIMS`] dimensions and then how many there
/// were: `[1, 1, 1, 1, 1, 1, 1, 1, … (200000 dimensions)]`.
pub fn shape(dims: &[u64]) -> String {
    let mut out = String::from("[");
    for (i, d) in dims.iter().take(MAX_DIMS).enumerate() {
        if i > 0 {
            out.push_str(", ");
        }
        let _ = write!(out, "{d}");
    }
    if dims.len() > MAX_DIMS {
        let _ = write!(out, ", … ({} dimensions)", dims.len());
    }
    out.push(']');
    out
}

/// `message` cut to at most [`MAX_STATUS_BYTES`] bytes at a character boundary.
pub fn capped(mut message: String) -> String {
    if message.len() > MAX_STATUS_BYTES {
        let mut end = MAX_STATUS_BYTES - '…'.len_utf8();
        while !message.is_char_boundary(end) {
            end -= 1;
        }
        message.truncate(end);
        message.push('…');
    }
    message
}

/// A status with a capped message.
pub fn status(code: tonic::Code, message: impl Into<String>) -> tonic::Status {
    tonic::Status::new(code, capped(message.into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn newlines_escapes_and_quotes_are_escaped() {
        assert_eq!(quoted("host\nINFO forged"), r#""host\nINFO forged""#);
        assert_eq!(quoted("\u{1b}[31mred"), r#""\u{1b}[31mred""#);
        assert_eq!(quoted("a\"b\\c"), r#""a\"b\\c""#);
        assert_eq!(quoted("\r\t"), r#""\r\t""#);
        assert_eq!(quoted("rtl\u{202e}txt"), r#""rtl\u{202e}txt""#);
        assert_eq!(quoted("naïve ✓"), "\"naïve ✓\"");
        for s in ["x\ny", "\u{1b}", "\u{2028}", "\u{0}"] {
            let q = quoted(s);
            assert!(q.chars().all(|c| !c.is_control() && !is_format_or_separator(c)), "{q:?}");
        }
    }

    #[test]
    fn long_strings_are_cut_and_say_how_long_they_were() {
        let long = "r".repeat(200_000);
        let q = quoted(&long);
        assert_eq!(q, format!("\"{}…\" (200000 bytes)", "r".repeat(MAX_CHARS)));
        let exact = "e".repeat(MAX_CHARS);
        assert_eq!(quoted(&exact), format!("\"{exact}\""), "nothing cut, nothing said");
        // Escaped characters count as one character each: the output stays bounded.
        let nl = "\n".repeat(10_000);
        assert!(quoted(&nl).len() < 2 * MAX_CHARS + 32, "{}", quoted(&nl).len());
    }

    #[test]
    fn shapes_show_at_most_eight_dimensions() {
        assert_eq!(shape(&[33, 16, 4]), "[33, 16, 4]");
        assert_eq!(shape(&[]), "[]");
        let big = vec![1u64; 200_000];
        assert_eq!(shape(&big), "[1, 1, 1, 1, 1, 1, 1, 1, … (200000 dimensions)]");
    }

    #[test]
    fn status_messages_are_capped_at_a_character_boundary() {
        let m = capped("é".repeat(2000));
        assert!(m.len() <= MAX_STATUS_BYTES && m.ends_with('…'), "{}", m.len());
        assert_eq!(capped("short".into()), "short");
        assert_eq!(status(tonic::Code::InvalidArgument, "x".repeat(5000)).message().len(), MAX_STATUS_BYTES);
    }
}
