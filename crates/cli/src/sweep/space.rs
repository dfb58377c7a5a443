//! The search space of `herd sweep`: grid keys (every combination) and random keys (sampled
//! per trial), both over `--set` config keys.

use anyhow::{Context, Result, bail};
use herd_learner::config::split_overrides;
use rand::Rng;

/// How a random key is drawn.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Distribution {
    /// Uniform in `[lo, hi]`.
    Uniform(f64, f64),
    /// Log-uniform in `[lo, hi]` (`lo > 0`): uniform in the exponent.
    LogUniform(f64, f64),
    /// A uniform integer in `lo..=hi`.
    Int(i64, i64),
    /// One of these TOML literals.
    Choice(Vec<String>),
}

/// The whole space: grid keys with their values, random keys with their distributions.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct Space {
    /// `--grid KEY=V1,V2,…`.
    pub grid: Vec<(String, Vec<String>)>,
    /// `--random KEY=DIST`.
    pub random: Vec<(String, Distribution)>,
}

fn key_value(arg: &str, flag: &str) -> Result<(String, String)> {
    let (k, v) = arg.split_once('=').with_context(|| format!("{flag} {arg:?}: expected KEY=…"))?;
    let k = k.trim();
    if k.is_empty() || v.trim().is_empty() {
        bail!("{flag} {arg:?}: expected KEY=…");
    }
    Ok((k.to_string(), v.trim().to_string()))
}

/// `KEY=V1,V2,…`: values separated by commas outside brackets and quotes (`policy.hidden=[64,
/// 64],[32, 32]` is two values).
pub(crate) fn parse_grid(arg: &str) -> Result<(String, Vec<String>)> {
    let (k, v) = key_value(arg, "--grid")?;
    let values = split_overrides(&v);
    if values.is_empty() {
        bail!("--grid {arg:?}: no values");
    }
    Ok((k, values))
}

/// `KEY=LO..HI` (uniform), `KEY=log:LO..HI` (log-uniform), `KEY=int:LO..HI` (integers, both
/// ends included) or `KEY=choice:A,B,…`.
pub(crate) fn parse_random(arg: &str) -> Result<(String, Distribution)> {
    let (k, v) = key_value(arg, "--random")?;
    let bad = |why: &str| {
        anyhow::anyhow!("--random {arg:?}: {why} (KEY=LO..HI, log:LO..HI, int:LO..HI or choice:A,B)")
    };
    let (kind, range) = match v.split_once(':') {
        Some((kind @ ("log" | "int" | "choice"), rest)) => (kind, rest),
        _ => ("uniform", v.as_str()),
    };
    if kind == "choice" {
        let options = split_overrides(range);
        if options.is_empty() {
            return Err(bad("no choices"));
        }
        return Ok((k, Distribution::Choice(options)));
    }
    let (lo, hi) = range.split_once("..").ok_or_else(|| bad("no LO..HI"))?;
    let d = if kind == "int" {
        let (lo, hi): (i64, i64) = (
            lo.trim().parse().map_err(|_| bad("LO is not an integer"))?,
            hi.trim().parse().map_err(|_| bad("HI is not an integer"))?,
        );
        if lo > hi {
            return Err(bad("LO > HI"));
        }
        Distribution::Int(lo, hi)
    } else {
        let (lo, hi): (f64, f64) = (
            lo.trim().parse().map_err(|_| bad("LO is not a number"))?,
            hi.trim().parse().map_err(|_| bad("HI is not a number"))?,
        );
        if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
            return Err(bad("LO and HI must be finite with LO <= HI"));
        }
        if kind == "log" {
            if lo <= 0.0 {
                return Err(bad("a log range needs LO > 0"));
            }
            Distribution::LogUniform(lo, hi)
        } else {
            Distribution::Uniform(lo, hi)
        }
    };
    Ok((k, d))
}

impl Distribution {
    /// One draw, as a TOML literal.
    pub(crate) fn sample(&self, rng: &mut impl Rng) -> String {
        match self {
            Distribution::Uniform(lo, hi) => format!("{:?}", rng.random_range(*lo..=*hi)),
            Distribution::LogUniform(lo, hi) => format!("{:?}", rng.random_range(lo.ln()..=hi.ln()).exp()),
            Distribution::Int(lo, hi) => rng.random_range(*lo..=*hi).to_string(),
            Distribution::Choice(options) => options[rng.random_range(0..options.len())].clone(),
        }
    }
}

impl Space {
    /// Every combination of the grid's values (one empty combination without grid keys), in
    /// the order the keys were given, the last key varying fastest.
    pub(crate) fn grid_points(&self) -> Vec<Vec<(String, String)>> {
        let mut points = vec![Vec::new()];
        for (key, values) in &self.grid {
            points = points
                .into_iter()
                .flat_map(|p| {
                    values.iter().map(move |v| {
                        let mut q = p.clone();
                        q.push((key.clone(), v.clone()));
                        q
                    })
                })
                .collect();
        }
        points
    }

    /// The trials: each grid point `per_point` times, each with a fresh draw of every random
    /// key.
    pub(crate) fn trials(&self, per_point: usize, rng: &mut impl Rng) -> Vec<Vec<(String, String)>> {
        let mut out = Vec::new();
        for point in self.grid_points() {
            for _ in 0..per_point.max(1) {
                let mut t = point.clone();
                for (key, d) in &self.random {
                    t.push((key.clone(), d.sample(rng)));
                }
                out.push(t);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn grid_keys_multiply_and_random_keys_stay_in_range() {
        let space = Space {
            grid: vec![
                parse_grid("ppo.lr=1e-3,3e-4").unwrap(),
                parse_grid("policy.hidden=[64, 64],[32, 32]").unwrap(),
            ],
            random: vec![
                parse_random("ppo.ent_coef=log:1e-4..1e-1").unwrap(),
                parse_random("ppo.epochs=int:2..4").unwrap(),
                parse_random("ppo.gamma=0.9..0.99").unwrap(),
                parse_random("policy.activation=choice:\"tanh\",\"relu\"").unwrap(),
            ],
        };
        let points = space.grid_points();
        assert_eq!(points.len(), 4);
        assert_eq!(
            points[1],
            [("ppo.lr".into(), "1e-3".into()), ("policy.hidden".into(), "[32, 32]".into())]
        );
        let mut rng = rand::rngs::SmallRng::seed_from_u64(1);
        let trials = space.trials(50, &mut rng);
        assert_eq!(trials.len(), 200);
        let mut exponents = Vec::new();
        for t in &trials {
            let v: std::collections::HashMap<&str, &str> =
                t.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
            let ent: f64 = v["ppo.ent_coef"].parse().unwrap();
            assert!((1e-4..=1e-1).contains(&ent), "{ent}");
            exponents.push(ent.log10());
            assert!(["2", "3", "4"].contains(&v["ppo.epochs"]));
            let g: f64 = v["ppo.gamma"].parse().unwrap();
            assert!((0.9..=0.99).contains(&g));
            assert!(["\"tanh\"", "\"relu\""].contains(&v["policy.activation"]));
        }
        // Log-uniform: the exponents spread evenly over [-4, -1], mean near -2.5.
        let mean = exponents.iter().sum::<f64>() / exponents.len() as f64;
        assert!((mean + 2.5).abs() < 0.25, "{mean}");
        assert!(exponents.iter().any(|e| *e < -3.5) && exponents.iter().any(|e| *e > -1.5));
    }

    #[test]
    fn bad_ranges_are_refused_with_the_argument() {
        for (arg, want) in [
            ("ppo.lr=log:0..1", "LO > 0"),
            ("ppo.lr=1..0", "LO <= HI"),
            ("ppo.epochs=int:a..3", "not an integer"),
            ("ppo.lr", "expected KEY="),
            ("ppo.lr=3", "no LO..HI"),
        ] {
            let e = parse_random(arg).unwrap_err().to_string();
            assert!(e.contains(arg) && e.contains(want), "{arg}: {e}");
        }
        assert!(parse_grid("ppo.lr=").is_err());
    }
}
