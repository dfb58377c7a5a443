//! Where a config comes from: a preset compiled into the binary (every `configs/*.toml` of the
//! repository, named by its file stem, so `herd train cartpole-ppo` works from any directory and
//! after `cargo install`), or a TOML file by path.
//!
//! A preset's leading comment lines are its description; a comment line
//! `# Time here: …` says how long it takes on the reference machine (`herd presets` shows both).

use std::path::PathBuf;

use crate::error::LearnerError;

// `PRESETS: &[(&str, &str)]`, written by build.rs from configs/*.toml.
include!(concat!(env!("OUT_DIR"), "/presets.rs"));

/// The preset `herd train` runs when given none.
pub const DEFAULT_PRESET: &str = "cartpole-impala";

/// A preset compiled into the binary.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Preset {
    /// Its name: the file stem in `configs/` (`cartpole-ppo`).
    pub name: &'static str,
    /// The TOML text, as in the file.
    pub text: &'static str,
}

impl Preset {
    /// Every preset, by name.
    pub fn all() -> impl Iterator<Item = Preset> {
        PRESETS.iter().map(|&(name, text)| Preset { name, text })
    }

    /// The preset called `name`.
    pub fn get(name: &str) -> Option<Preset> {
        Self::all().find(|p| p.name == name)
    }

    /// The leading comment block up to the first blank line or key, without the `#`s and
    /// without the `Time here` line: one paragraph.
    pub fn description(&self) -> String {
        self.header()
            .filter(|l| !is_time_line(l))
            .filter(|l| !l.starts_with("Every key"))
            .collect::<Vec<_>>()
            .join(" ")
    }

    /// What the `# Time here: …` comment line says (how long the preset takes to solve on the
    /// machine whose figures BENCHMARKS.md holds), if it has one.
    pub fn time_here(&self) -> Option<&'static str> {
        self.header().find(|l| is_time_line(l)).map(|l| l["Time here:".len()..].trim())
    }

    fn header(&self) -> impl Iterator<Item = &'static str> {
        self.text
            .lines()
            .map(str::trim)
            .take_while(|l| l.starts_with('#'))
            .map(|l| l.trim_start_matches('#').trim())
    }
}

fn is_time_line(line: &str) -> bool {
    line.starts_with("Time here:")
}

/// Where a training config comes from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ConfigSource {
    /// A preset compiled into the binary.
    Preset(Preset),
    /// A TOML file.
    File(PathBuf),
}

impl ConfigSource {
    /// Resolves what a user typed: an existing file is that file; otherwise a preset's name; a
    /// path that names no file (it has a `/` or ends in `.toml`) and an unknown name are errors
    /// that say what was tried and list the presets.
    pub fn resolve(arg: &str) -> Result<Self, LearnerError> {
        let path = PathBuf::from(arg);
        if path.is_file() {
            return Ok(ConfigSource::File(path));
        }
        if let Some(p) = Preset::get(arg) {
            return Ok(ConfigSource::Preset(p));
        }
        let names: Vec<&str> = Preset::all().map(|p| p.name).collect();
        let looks_like_path = arg.contains('/') || arg.contains('\\') || arg.ends_with(".toml");
        let mut msg = if looks_like_path {
            format!("{arg}: no such config file")
        } else {
            format!("{arg:?} is neither a preset nor a config file")
        };
        if let Some(close) = closest(arg, &names) {
            msg.push_str(&format!("; did you mean the preset {close:?}?"));
        }
        msg.push_str(&format!(" (presets: {}; `herd presets` describes them)", names.join(", ")));
        Err(LearnerError::Config(msg))
    }

    /// The TOML text.
    pub fn read(&self) -> Result<String, LearnerError> {
        match self {
            ConfigSource::Preset(p) => Ok(p.text.to_string()),
            ConfigSource::File(path) => std::fs::read_to_string(path)
                .map_err(|e| LearnerError::Config(format!("{}: {e}", path.display()))),
        }
    }

    /// How messages name it: the path, or `preset NAME`.
    pub fn label(&self) -> String {
        match self {
            ConfigSource::Preset(p) => format!("preset {}", p.name),
            ConfigSource::File(path) => path.display().to_string(),
        }
    }

    /// The string that resolves to this source again (for a child process's `--config`).
    pub fn arg(&self) -> String {
        match self {
            ConfigSource::Preset(p) => p.name.to_string(),
            ConfigSource::File(path) => path.display().to_string(),
        }
    }
}

/// The preset name nearest to `arg` (by edit distance of the name or of a path's file stem),
/// when it is near enough to be a typo.
fn closest<'a>(arg: &str, names: &[&'a str]) -> Option<&'a str> {
    let stem = std::path::Path::new(arg).file_stem().and_then(|s| s.to_str()).unwrap_or(arg);
    names
        .iter()
        .map(|n| (edit_distance(stem, n), *n))
        .filter(|&(d, n)| d <= (n.len() / 3).max(2))
        .min()
        .map(|(_, n)| n)
}

fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut prev = row[0];
        row[0] = i + 1;
        for (j, cb) in b.iter().enumerate() {
            let cur = row[j + 1];
            row[j + 1] = (prev + usize::from(ca != *cb)).min(row[j] + 1).min(cur + 1);
            prev = cur;
        }
    }
    row[b.len()]
}

/// The config overrides set in the environment: `HERD_SET="ppo.lr=3e-4,seed=2"`. Entries are
/// separated by commas, semicolons or newlines outside brackets and quotes (so
/// `HERD_SET='policy.hidden=[64, 64],seed=2'` is two). They apply before the command line's
/// `--set`, which wins.
pub fn env_overrides() -> Vec<String> {
    std::env::var(ENV_SET).map(|v| split_overrides(&v)).unwrap_or_default()
}

/// The variable [`env_overrides`] reads.
pub const ENV_SET: &str = "HERD_SET";

/// Splits a `HERD_SET` value into `KEY=VALUE` entries.
pub fn split_overrides(value: &str) -> Vec<String> {
    let mut out = Vec::new();
    let (mut depth, mut quote, mut cur) = (0i32, None::<char>, String::new());
    for ch in value.chars() {
        match (quote, ch) {
            (Some(q), c) if c == q => quote = None,
            (Some(_), _) => {}
            (None, '"' | '\'') => quote = Some(ch),
            (None, '[' | '{') => depth += 1,
            (None, ']' | '}') => depth -= 1,
            (None, ',' | ';' | '\n') if depth <= 0 => {
                out.push(std::mem::take(&mut cur));
                continue;
            }
            _ => {}
        }
        cur.push(ch);
    }
    out.push(cur);
    out.into_iter().map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_parses_and_the_default_exists() {
        assert!(Preset::get(DEFAULT_PRESET).is_some());
        let n = Preset::all().count();
        assert!(n >= 10, "only {n} presets compiled in");
        for p in Preset::all() {
            crate::config::TrainConfig::parse(p.text, &[]).unwrap_or_else(|e| panic!("{}: {e}", p.name));
            assert!(!p.description().is_empty(), "{} has no description comment", p.name);
        }
    }

    #[test]
    fn names_resolve_to_presets_and_typos_get_a_suggestion() {
        assert_eq!(ConfigSource::resolve("cartpole-ppo").unwrap().label(), "preset cartpole-ppo");
        let e = ConfigSource::resolve("cartpole-pop").unwrap_err().to_string();
        assert!(e.contains("did you mean the preset \"cartpole-ppo\""), "{e}");
        let e = ConfigSource::resolve("/no/such/dir/cartpole.toml").unwrap_err().to_string();
        assert!(e.contains("/no/such/dir/cartpole.toml: no such config file"), "{e}");
        assert!(e.contains("cartpole-impala"), "{e}");
        let e = ConfigSource::resolve("quux").unwrap_err().to_string();
        assert!(e.contains("\"quux\" is neither a preset nor a config file"), "{e}");
        assert!(!e.contains("did you mean"), "{e}");
    }

    #[test]
    fn herd_set_splits_outside_brackets_and_quotes() {
        assert_eq!(split_overrides("ppo.lr=3e-4,seed=2"), ["ppo.lr=3e-4", "seed=2"]);
        assert_eq!(
            split_overrides("policy.hidden=[64, 64]; env_id=\"a,b\"\nseed=3,"),
            ["policy.hidden=[64, 64]", "env_id=\"a,b\"", "seed=3"]
        );
        assert!(split_overrides(" ").is_empty());
    }
}
