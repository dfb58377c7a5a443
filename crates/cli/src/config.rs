//! `herd presets` (the presets compiled into the binary) and `herd config` (`show`: the resolved
//! config of a preset or file with each key's doc line; `schema`: its JSON Schema).

use anyhow::Result;
use clap::Subcommand;
use herd_learner::config::{
    ConfigSource, DEFAULT_PRESET, Preset, TrainConfig, annotated_toml, env_overrides, json_schema,
};

/// `herd config …`.
#[derive(Debug, Subcommand)]
pub(crate) enum ConfigCommand {
    /// The resolved config (defaults filled in, $HERD_SET and --set applied), every key under
    /// its doc line; the output is itself a valid config file.
    Show {
        /// A preset's name or a TOML file.
        #[arg(default_value = DEFAULT_PRESET, value_name = "PRESET|FILE")]
        config: String,
        /// Override a config key (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
    },
    /// The config's JSON Schema (for editors' TOML completion and checking, e.g. taplo).
    Schema,
}

/// Runs `herd config …`.
pub(crate) fn config_main(cmd: ConfigCommand) -> Result<()> {
    match cmd {
        ConfigCommand::Show { config, set } => {
            let source = ConfigSource::resolve(&config)?;
            let cfg = TrainConfig::from_source(&source, &[env_overrides(), set].concat())?;
            println!("# The resolved config of {} (`herd config show`).", source.label());
            print!("{}", annotated_toml(&cfg)?);
        }
        ConfigCommand::Schema => println!("{}", json_schema()),
    }
    Ok(())
}

/// `herd presets`: one line per preset — name, environment, algorithm, budget, the time it
/// takes on the machine of BENCHMARKS.md, and its description's first sentence.
pub(crate) fn presets_main(json: bool) -> Result<()> {
    let mut rows = Vec::new();
    for p in Preset::all() {
        let cfg = TrainConfig::parse(p.text, &[])?;
        rows.push((p, cfg));
    }
    if json {
        for (p, cfg) in &rows {
            let line = serde_json::json!({
                "name": p.name,
                "env_id": cfg.env_id,
                "algo": cfg.algo.name(),
                "total_env_steps": cfg.total_env_steps,
                "time_here": p.time_here(),
                "description": p.description(),
            });
            println!("{line}");
        }
        return Ok(());
    }
    let name_w = rows.iter().map(|(p, _)| p.name.len()).max().unwrap_or(4).max(6);
    let env_w = rows.iter().map(|(_, c)| c.env_id.chars().count()).max().unwrap_or(3).max(3);
    println!("{:name_w$}  {:env_w$}  {:6}  {:>9}  time here", "preset", "env", "algo", "budget");
    for (p, cfg) in &rows {
        println!(
            "{:name_w$}  {:env_w$}  {:6}  {:>9}  {}",
            p.name,
            cfg.env_id,
            cfg.algo.name(),
            steps(cfg.total_env_steps),
            p.time_here().unwrap_or("—").trim_end_matches('.'),
        );
    }
    println!(
        "\n`herd train PRESET` runs one (default {DEFAULT_PRESET}); `herd config show PRESET` prints \
         every key with its doc line."
    );
    Ok(())
}

fn steps(n: u64) -> String {
    if n >= 1_000_000 && n.is_multiple_of(100_000) {
        format!("{} M", n as f64 / 1e6)
    } else if n >= 1_000 && n.is_multiple_of(1_000) {
        format!("{} k", n / 1_000)
    } else {
        n.to_string()
    }
}
