//! The resolved config as a person reads it (`herd config show`): TOML in which every key is
//! preceded by the first paragraph of its doc comment, taken from the config's JSON Schema
//! (derived from the same structs with `schemars`, so the text cannot drift from the code).

use schemars::schema_for;
use serde_json::Value as Json;

use crate::config::TrainConfig;
use crate::error::LearnerError;

/// Doc lines are wrapped to this width (the `# ` included).
const WIDTH: usize = 96;

/// The JSON Schema (2020-12) of a training config, pretty-printed: editors with TOML schema
/// support (taplo, Even Better TOML) complete and check config files with it.
pub fn json_schema() -> String {
    serde_json::to_string_pretty(&schema_for!(TrainConfig)).unwrap_or_default()
}

/// `cfg` as TOML, each key and section under its doc comment. The text parses back to `cfg`.
pub fn annotated_toml(cfg: &TrainConfig) -> Result<String, LearnerError> {
    let schema = schema_for!(TrainConfig);
    let root = schema.as_value();
    let table = match toml::Value::try_from(cfg) {
        Ok(toml::Value::Table(t)) => t,
        Ok(_) => return Err(LearnerError::Config("the config is not a table".into())),
        Err(e) => return Err(LearnerError::Config(format!("cannot write config: {e}"))),
    };
    let mut out = String::new();
    let (sections, scalars): (Vec<_>, Vec<_>) = table.iter().partition(|(_, v)| v.is_table());
    for (key, value) in scalars {
        write_key(&mut out, root, root, key, value);
    }
    for (key, value) in sections {
        out.push('\n');
        comment(&mut out, property(root, root, key).and_then(description));
        out.push_str(&format!("[{}]\n", bare_or_quoted(key)));
        let node = property(root, root, key).map(|p| resolve(root, p)).unwrap_or(&Json::Null);
        if let toml::Value::Table(t) = value {
            for (k, v) in t {
                write_key(&mut out, root, node, k, v);
            }
        }
    }
    Ok(out)
}

fn write_key(out: &mut String, root: &Json, node: &Json, key: &str, value: &toml::Value) {
    comment(out, property(root, node, key).and_then(description));
    out.push_str(&format!("{} = {}\n", bare_or_quoted(key), inline(value)));
}

/// A value on one line: tables inline.
fn inline(v: &toml::Value) -> String {
    match v {
        toml::Value::Table(t) => {
            let items: Vec<String> =
                t.iter().map(|(k, v)| format!("{} = {}", bare_or_quoted(k), inline(v))).collect();
            if items.is_empty() { "{}".into() } else { format!("{{ {} }}", items.join(", ")) }
        }
        toml::Value::Array(a) => format!("[{}]", a.iter().map(inline).collect::<Vec<_>>().join(", ")),
        other => other.to_string(),
    }
}

fn bare_or_quoted(key: &str) -> String {
    if !key.is_empty() && key.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') {
        key.to_string()
    } else {
        toml::Value::String(key.to_string()).to_string()
    }
}

/// The first paragraph of `text` as `# ` lines.
fn comment(out: &mut String, text: Option<&str>) {
    let Some(text) = text else { return };
    let para = text.split("\n\n").next().unwrap_or("").split_whitespace().collect::<Vec<_>>();
    let mut line = String::from("#");
    for word in para {
        if line.len() + 1 + word.len() > WIDTH && line.len() > 1 {
            out.push_str(&line);
            out.push('\n');
            line = String::from("#");
        }
        line.push(' ');
        line.push_str(word);
    }
    if line.len() > 1 {
        out.push_str(&line);
        out.push('\n');
    }
}

fn description(node: &Json) -> Option<&str> {
    node.get("description").and_then(Json::as_str)
}

/// The schema of `key` in the object schema `node`, with `$ref`s, `anyOf`s and `oneOf`s
/// (`Option<Section>`) looked through to the alternative that has properties.
fn property<'a>(root: &'a Json, node: &'a Json, key: &str) -> Option<&'a Json> {
    resolve(root, node).get("properties")?.get(key)
}

/// Follows `$ref` into `$defs`, and into the first `anyOf`/`oneOf`/`allOf` branch that is an
/// object schema.
fn resolve<'a>(root: &'a Json, node: &'a Json) -> &'a Json {
    let mut node = node;
    for _ in 0..8 {
        if node.get("properties").is_some() {
            return node;
        }
        if let Some(r) = node.get("$ref").and_then(Json::as_str) {
            let name = r.rsplit('/').next().unwrap_or("");
            match root.get("$defs").and_then(|d| d.get(name)) {
                Some(next) => node = next,
                None => return node,
            }
            continue;
        }
        let branch = ["anyOf", "oneOf", "allOf"].iter().find_map(|k| {
            node.get(*k)?
                .as_array()?
                .iter()
                .find(|b| b.get("$ref").is_some() || b.get("properties").is_some())
        });
        match branch {
            Some(b) => node = b,
            None => return node,
        }
    }
    node
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Preset;

    #[test]
    fn every_preset_shows_with_doc_lines_and_parses_back() {
        for p in Preset::all() {
            let cfg = TrainConfig::parse(p.text, &[]).unwrap();
            let shown = annotated_toml(&cfg).unwrap();
            assert_eq!(TrainConfig::parse(&shown, &[]).unwrap(), cfg, "{}:\n{shown}", p.name);
            // The top-level keys and the sections carry their doc comments.
            assert!(shown.contains("# Seed of the whole run"), "{}:\n{shown}", p.name);
            assert!(shown.contains("# Actor processes and what each one runs.\n[actors]\n"), "{shown}");
            assert!(shown.contains("# Environments per actor"), "{}:\n{shown}", p.name);
        }
        let cfg = TrainConfig::parse(Preset::get("cartpole-impala").unwrap().text, &[]).unwrap();
        let shown = annotated_toml(&cfg).unwrap();
        assert!(shown.contains("# Discount γ.\ngamma = 0.99\n"), "{shown}");
        assert!(shown.contains("# V-trace ρ̄ (paper: 1).\nclip_rho_threshold = 1.0\n"), "{shown}");
    }

    #[test]
    fn the_schema_describes_every_section() {
        let schema: Json = serde_json::from_str(&json_schema()).unwrap();
        for section in
            ["env", "actors", "policy", "impala", "ppo", "dqn", "sac", "replay", "learner", "server"]
        {
            let p = property(&schema, &schema, section).unwrap_or_else(|| panic!("no {section}"));
            assert!(description(p).is_some(), "{section} has no description");
            assert!(resolve(&schema, p).get("properties").is_some(), "{section} resolves to no object");
        }
    }
}
