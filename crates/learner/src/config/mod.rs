//! The training configuration: TOML, one struct per concern, every field documented, unknown
//! keys rejected, values validated once at load with messages naming the key and the range.
//!
//! `--set KEY=VALUE` overrides any key by its dotted path (`impala.lr=3e-4`,
//! `actors.count=4`, `seed=7`): the value is read as a TOML literal (a bare word is taken as a
//! string), applied to the parsed document, and the whole document is then deserialised and
//! validated as if it had been written in the file.
//!
//! Each section's struct, with its defaults and the `check` of its own keys, lives in
//! `sections/` (the algorithms' hyperparameters, and the run around them); the messages are
//! written in one place, `check.rs`. What ties sections together is checked here.

mod check;
pub mod device;
mod preset;
mod sections;
mod show;

use std::path::Path;

use herd_core::env::{EnvDescription, EnvInfo};
use serde::{Deserialize, Serialize};

use crate::error::LearnerError;
use check::Check;
pub use preset::{ConfigSource, DEFAULT_PRESET, ENV_SET, Preset, env_overrides, split_overrides};
pub use sections::{
    ActivationName, ActorsConfig, ConvConfig, ConvKindName, DqnConfig, EnvConfig, EvalConfig,
    ImageLayoutName, ImpalaConfig, LearnerConfig, MAX_MLP_INPUTS, OptimizerName, PolicyConfig, PpoConfig,
    PpoMode, RecurrentConfig, RecurrentKindName, ReplayConfig, SacConfig, ScheduleName, ServerConfig,
    SolveOn,
};
pub use show::{annotated_toml, json_schema};

/// Which learning algorithm the learner runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Algo {
    /// IMPALA: V-trace off-policy actor-critic (Espeholt et al. 2018).
    Impala,
    /// PPO: clipped surrogate objective with GAE (Schulman et al. 2017), synchronous or
    /// asynchronous with V-trace-corrected advantages (APPO).
    Ppo,
    /// DQN family, Ape-X style: n-step double DQN with dueling heads and prioritised replay
    /// (Horgan et al. 2018).
    Dqn,
    /// Soft actor-critic with twin Q networks and automatic temperature (Haarnoja et al. 2018).
    Sac,
}

impl Algo {
    /// The name used in configs, `Status` and summaries.
    pub fn name(self) -> &'static str {
        match self {
            Algo::Impala => "impala",
            Algo::Ppo => "ppo",
            Algo::Dqn => "dqn",
            Algo::Sac => "sac",
        }
    }
}

/// Everything a run needs. Written back, resolved, into the run directory as `config.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// The learning algorithm.
    pub algo: Algo,
    /// Id of the environment: a built-in (`herd env list`), a user's own registered in their
    /// actor, or `gym:<Gymnasium id>` for the Gymnasium bridge.
    pub env_id: String,
    /// Seed of the whole run: policy init, actors' environments and sampling.
    pub seed: u64,
    /// Training stops after this many environment steps (transitions trained on).
    pub total_env_steps: u64,
    /// The environment's spaces, time limit and solve threshold (filled in for built-in ids).
    #[serde(default)]
    pub env: EnvConfig,
    /// Actor processes and what each one runs.
    #[serde(default)]
    pub actors: ActorsConfig,
    /// The policy network.
    #[serde(default)]
    pub policy: PolicyConfig,
    /// IMPALA's hyperparameters (algo = "impala").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub impala: Option<ImpalaConfig>,
    /// PPO's hyperparameters (algo = "ppo").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ppo: Option<PpoConfig>,
    /// DQN's hyperparameters (algo = "dqn").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dqn: Option<DqnConfig>,
    /// SAC's hyperparameters (algo = "sac").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sac: Option<SacConfig>,
    /// The replay buffer of the replay-based algorithms (dqn, sac).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replay: Option<ReplayConfig>,
    /// The learner's queue, weight publishing and checkpoints.
    #[serde(default)]
    pub learner: LearnerConfig,
    /// The gRPC server.
    #[serde(default)]
    pub server: ServerConfig,
    /// Periodic evaluation, the best checkpoint and what "solved" is judged on.
    #[serde(default)]
    pub eval: EvalConfig,
}

impl TrainConfig {
    /// Reads `path`, applies `overrides` (`KEY=VALUE`), and validates.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self, LearnerError> {
        Self::from_source(&ConfigSource::File(path.to_path_buf()), overrides)
    }

    /// Reads a preset or a file, applies `overrides` (`KEY=VALUE`), and validates; errors name
    /// the source.
    pub fn from_source(source: &ConfigSource, overrides: &[String]) -> Result<Self, LearnerError> {
        let text = source.read()?;
        Self::parse(&text, overrides).map_err(|e| match e {
            LearnerError::Config(m) => LearnerError::Config(format!("{}: {m}", source.label())),
            other => other,
        })
    }

    /// Parses TOML text, applies `overrides`, and validates.
    pub fn parse(text: &str, overrides: &[String]) -> Result<Self, LearnerError> {
        let mut doc: toml::Table = toml::from_str(text).map_err(|e| LearnerError::Config(e.to_string()))?;
        for o in overrides {
            apply_override(&mut doc, o)?;
        }
        let mut cfg: TrainConfig =
            serde_path_to_error::deserialize(toml::Value::Table(doc)).map_err(|e| {
                let path = e.path().to_string();
                let message = e.into_inner().message().to_string();
                LearnerError::Config(if path == "." { message } else { format!("{path}: {message}") })
            })?;
        cfg.fill_defaults();
        cfg.validate()?;
        Ok(cfg)
    }

    /// Gives the chosen algorithm's sections their defaults when the file has none, so that the
    /// resolved config shows every value in use.
    fn fill_defaults(&mut self) {
        self.env.fill_from_builtin(&self.env_id);
        match self.algo {
            Algo::Impala => {
                self.impala.get_or_insert_with(Default::default);
            }
            Algo::Ppo => {
                self.ppo.get_or_insert_with(Default::default);
            }
            Algo::Dqn => {
                self.dqn.get_or_insert_with(Default::default);
                self.replay.get_or_insert_with(Default::default);
            }
            Algo::Sac => {
                self.sac.get_or_insert_with(Default::default);
                self.replay.get_or_insert_with(Default::default);
            }
        }
    }

    /// IMPALA's section (its defaults when absent).
    pub fn impala(&self) -> ImpalaConfig {
        self.impala.clone().unwrap_or_default()
    }

    /// PPO's section.
    pub fn ppo(&self) -> PpoConfig {
        self.ppo.clone().unwrap_or_default()
    }

    /// DQN's section.
    pub fn dqn(&self) -> DqnConfig {
        self.dqn.clone().unwrap_or_default()
    }

    /// SAC's section.
    pub fn sac(&self) -> SacConfig {
        self.sac.clone().unwrap_or_default()
    }

    /// The replay section.
    pub fn replay(&self) -> ReplayConfig {
        self.replay.clone().unwrap_or_default()
    }

    /// The resolved configuration as TOML.
    pub fn to_toml(&self) -> Result<String, LearnerError> {
        toml::to_string_pretty(self).map_err(|e| LearnerError::Config(format!("cannot write config: {e}")))
    }

    /// Checks every value against its allowed range, and the sections against each other and the
    /// algorithm. Every error is reported, in the fixed order of the checks below, in one
    /// [`LearnerError::Config`].
    pub fn validate(&self) -> Result<(), LearnerError> {
        let mut c = Check::new();
        c.require(!self.env_id.is_empty(), "env_id", "\"\"", "an environment id");
        c.section("env", |c| self.env.check(c, &self.env_id, self.policy.conv.is_some()));
        c.at_least("total_env_steps", self.total_env_steps, 1);
        c.section("actors", |c| self.actors.check(c));
        c.section("policy", |c| self.policy.check(c));
        self.check_sections_match_algo(&mut c);
        if self.learner.device != "cpu" {
            let ok = matches!(self.algo, Algo::Impala | Algo::Ppo)
                && self.policy.conv.is_none()
                && self.policy.recurrent.is_none();
            c.require(
                ok,
                "learner.device",
                format_args!("{:?}", self.learner.device),
                "\"cpu\" for dqn, sac and convolutional or recurrent policies (their GPU path is not built yet)",
            );
        }
        if self.learner.deterministic {
            c.require(
                self.actors.count == 1,
                "actors.count",
                self.actors.count,
                "1 with learner.deterministic",
            );
        }
        if let Some(p) = &self.ppo {
            c.section("ppo", |c| p.check(c, &self.actors));
        }
        if let Some(r) = &self.replay {
            c.section("replay", |c| r.check(c));
        }
        if let Some(d) = &self.dqn {
            c.section("dqn", |c| d.check(c));
        }
        if let Some(s) = &self.sac {
            c.section("sac", |c| s.check(c));
        }
        if let Some(i) = &self.impala {
            c.section("impala", |c| i.check(c));
        }
        c.section("learner", |c| self.learner.check(c));
        c.section("server", |c| self.server.check(c));
        // Each of the run's actors holds a rollout stream: a cap below their number would
        // refuse some of them (RESOURCE_EXHAUSTED) for the whole run.
        c.require(
            self.server.max_rollout_streams >= self.actors.count,
            "server.max_rollout_streams",
            self.server.max_rollout_streams,
            format_args!("≥ actors.count ({})", self.actors.count),
        );
        c.section("eval", |c| self.eval.check(c, &self.env_id));
        c.finish()
    }

    /// Only the algorithm's own sections are present, and the algorithm can act in the
    /// environment's action space.
    fn check_sections_match_algo(&self, c: &mut Check) {
        let algo = self.algo.name();
        for (section, present, used) in [
            ("impala", self.impala.is_some(), self.algo == Algo::Impala),
            ("ppo", self.ppo.is_some(), self.algo == Algo::Ppo),
            ("dqn", self.dqn.is_some(), self.algo == Algo::Dqn),
            ("sac", self.sac.is_some(), self.algo == Algo::Sac),
            ("replay", self.replay.is_some(), matches!(self.algo, Algo::Dqn | Algo::Sac)),
        ] {
            c.require(
                !present || used,
                &format!("[{section}]"),
                "present",
                format_args!("absent with algo = {algo:?}"),
            );
        }
        // The learners that unroll sequences from their carried core state: IMPALA and PPO
        // (sync and async). DQN and SAC sample single transitions from replay.
        c.require(
            self.policy.recurrent.is_none() || matches!(self.algo, Algo::Impala | Algo::Ppo),
            "policy.recurrent",
            "present",
            format_args!("absent with algo = {algo:?} (recurrent policies train with impala or ppo)"),
        );
        c.require(
            self.policy.conv.is_none() || self.algo != Algo::Sac,
            "policy.conv",
            "present",
            format_args!("absent with algo = {algo:?} (convolutional torsos serve impala, ppo and dqn)"),
        );
        c.require(
            self.learner.rollout_window == 0
                || !self.ppo.as_ref().is_some_and(|p| self.algo == Algo::Ppo && p.mode == PpoMode::Sync),
            "learner.rollout_window",
            self.learner.rollout_window,
            "0 with sync PPO (its actors hold their credits while they wait for each new version)",
        );
        if let Some(obs) = &self.env.observation_space
            && let Some(conv) = self.policy.conv_spec(obs)
            && let Err(e) = conv.validate(obs.observation_dim())
        {
            c.require(false, "policy.conv", format_args!("{:?} on {obs}", conv.kind.name()), e);
        }
        if self.env.observation_dtype == Some(herd_core::observations::ObsDType::U8) {
            let normalised = self.impala.as_ref().is_some_and(|i| i.normalize_observations)
                || self.ppo.as_ref().is_some_and(|p| p.normalize_observations);
            c.require(
                !normalised,
                &format!("{algo:?}.normalize_observations").to_lowercase(),
                true,
                format_args!("false for {}'s byte (u8) observations", self.env_id),
            );
        }
        // Missing spaces are reported by [env]; there is no action space to check then.
        if let Some(space) = &self.env.action_space {
            let continuous = space.is_continuous();
            c.require(
                self.algo != Algo::Dqn || !continuous,
                "algo",
                format_args!("{algo:?}"),
                format_args!("an algorithm for continuous actions on {} (dqn needs Discrete)", self.env_id),
            );
            c.require(
                self.algo != Algo::Sac || continuous,
                "algo",
                format_args!("{algo:?}"),
                format_args!("an algorithm for discrete actions on {} (sac needs a Box)", self.env_id),
            );
        }
    }

    /// The size of the fleet's rollout window (`learner.rollout_window`; `None`: unbounded).
    pub fn rollout_window(&self) -> Option<u32> {
        let l = &self.learner;
        if l.deterministic {
            return None;
        }
        // Rollouts consumed per weights version: an IMPALA update takes `batch_rollouts` and a
        // version is published every `publish_every` updates; an APPO iteration takes
        // `batch_rollouts` and publishes once.
        let per_version = match (self.algo, &self.impala, &self.ppo) {
            (Algo::Impala, Some(i), _) => u64::from(i.batch_rollouts) * u64::from(l.publish_every),
            (Algo::Ppo, _, Some(p)) if p.mode == PpoMode::Async => u64::from(p.batch_rollouts),
            _ => return (l.rollout_window > 0).then_some(l.rollout_window),
        };
        if l.rollout_window > 0 {
            return Some(l.rollout_window);
        }
        // Half the lag budget for the rollouts ahead of a new one, half for its actor's weights
        // to arrive.
        let fits = (l.max_policy_lag.saturating_mul(per_version) / 2).max(herd_wire::ROLLOUT_CREDITS as u64);
        Some(fits.min(u64::from(u32::MAX)) as u32)
    }

    /// The seed of the evaluation environments.
    pub fn eval_seed(&self) -> u64 {
        self.eval.seed.unwrap_or(self.seed.wrapping_add(1_000_000))
    }

    /// The mean return at which the run counts as solved.
    pub fn solve_threshold(&self) -> f64 {
        self.env.solve_threshold.unwrap_or(f64::INFINITY)
    }

    /// The environment as `Describe` sends it to the actors.
    pub fn env_description(&self) -> EnvDescription {
        self.env.description(&self.env_id)
    }

    /// The environment's id, spaces, time limit and threshold.
    pub fn env_info(&self) -> EnvInfo {
        self.env_description().info
    }
}

/// Applies one `a.b.c=value` override to a parsed document.
fn apply_override(doc: &mut toml::Table, o: &str) -> Result<(), LearnerError> {
    let (key, raw) =
        o.split_once('=').ok_or_else(|| LearnerError::Config(format!("--set {o:?}: expected KEY=VALUE")))?;
    let key = key.trim();
    // A TOML literal (number, bool, array, quoted string); anything else is a bare string.
    let value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.trim().to_string()));
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(LearnerError::Config(format!("--set {o:?}: empty key component")));
    }
    let mut table = doc;
    for p in &parts[..parts.len() - 1] {
        let entry = table.entry(p.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        table = entry
            .as_table_mut()
            .ok_or_else(|| LearnerError::Config(format!("--set {o:?}: {p} is not a table")))?;
    }
    table.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = "algo = \"impala\"\nenv_id = \"CartPole-v1\"\nseed = 1\ntotal_env_steps = 1000\n";

    #[test]
    fn the_rollout_stream_cap_admits_every_actor_of_the_run() {
        let sets = ["actors.count=8".to_string(), "server.max_rollout_streams=4".to_string()];
        let e = TrainConfig::parse(MINIMAL, &sets).unwrap_err().to_string();
        assert!(e.contains("server.max_rollout_streams = 4") && e.contains("≥ actors.count (8)"), "{e}");
        let sets = ["actors.count=8".to_string(), "server.max_rollout_streams=8".to_string()];
        TrainConfig::parse(MINIMAL, &sets).unwrap();
    }

    /// `learner.device`: the CPU by default and on request; a GPU refused by a CPU build with
    /// the feature to build, and for the algorithms and policies without a GPU path in any
    /// build; a malformed name with what is allowed.
    #[test]
    fn the_learner_device_is_checked_when_the_config_loads() {
        assert_eq!(TrainConfig::parse(MINIMAL, &[]).unwrap().learner.device, "cpu");
        TrainConfig::parse(MINIMAL, &["learner.device=cpu".into()]).unwrap();
        let e = TrainConfig::parse(MINIMAL, &["learner.device=gpu0".into()]).unwrap_err().to_string();
        assert!(e.contains("learner.device = \"gpu0\"") && e.contains("\"cpu\" or \"cuda:N\""), "{e}");
        let gpu = TrainConfig::parse(MINIMAL, &["learner.device=cuda:0".into()]);
        if cfg!(feature = "cuda") {
            gpu.unwrap();
        } else {
            let e = gpu.unwrap_err().to_string();
            assert!(e.contains("built without CUDA") && e.contains("--features cuda"), "{e}");
        }
        let dqn = MINIMAL.replace("algo = \"impala\"", "algo = \"dqn\"");
        assert_ne!(dqn, MINIMAL);
        let e = TrainConfig::parse(&dqn, &["learner.device=cuda:0".into()]).unwrap_err().to_string();
        assert!(e.contains("\"cpu\" for dqn, sac and convolutional or recurrent policies"), "{e}");
        let lstm =
            ["learner.device=cuda:0".into(), "policy.recurrent={ kind = \"lstm\", hidden = 64 }".into()];
        let e = TrainConfig::parse(MINIMAL, &lstm).unwrap_err().to_string();
        assert!(e.contains("convolutional or recurrent policies"), "{e}");
    }

    #[test]
    fn env_is_filled_for_built_ins_and_required_otherwise() {
        let c = TrainConfig::parse(MINIMAL, &[]).unwrap();
        assert_eq!(c.env_info(), herd_core::env::EnvInfo::builtin("CartPole-v1").unwrap());
        assert_eq!(c.solve_threshold(), 475.0);
        let own = MINIMAL.replace("CartPole-v1", "Catch-v0");
        let e = TrainConfig::parse(&own, &[]).unwrap_err().to_string();
        assert!(
            e.contains("env.observation_space = missing") && e.contains("env.action_space = missing"),
            "{e}"
        );
        let c = TrainConfig::parse(
            &format!(
                "{own}[env]\nobservation_space = {{ kind = \"box\", low = 0.0, high = 1.0, shape = [10, 5] }}\n\
                 action_space = {{ kind = \"discrete\", n = 3 }}\nsolve_threshold = 0.8\n"
            ),
            &[],
        )
        .unwrap();
        let info = c.env_info();
        assert_eq!((info.observation_space.observation_dim(), info.max_episode_steps), (50, None));
        // The resolved config reads back to the same run.
        assert_eq!(TrainConfig::parse(&c.to_toml().unwrap(), &[]).unwrap(), c);
        for (set, msg) in [
            ("env.action_space={ kind = \"discrete\", n = 3 }", "CartPole-v1's own Discrete(2)"),
            ("env.imports=[\"minatar\"]", "empty for a non-gym: id"),
            ("env.vectorization=\"async\"", "\"sync\" for a non-gym: id"),
        ] {
            let e = TrainConfig::parse(MINIMAL, &[set.into()]).unwrap_err().to_string();
            assert!(e.contains(msg), "{set}: {e}");
        }
        let pong = MINIMAL.replace("CartPole-v1", "gym:ALE/Pong-v5")
            + "[env]\nimports = [\"ale_py\"]\nobservation_space = { kind = \"box\", low = 0.0, high = 255.0, shape = [210, 160, 3] }\naction_space = { kind = \"discrete\", n = 6 }\n";
        let e = TrainConfig::parse(&pong, &[]).unwrap_err().to_string();
        assert!(e.contains("100800 components") && e.contains("convolutional torso"), "{e}");
        let ram =
            pong.replace("shape = [210, 160, 3]", "shape = [128]") + "kwargs = { obs_type = \"ram\" }\n";
        let c = TrainConfig::parse(&ram, &[]).unwrap();
        assert_eq!(c.env_description().bridge.kwargs_json.as_deref(), Some("{\"obs_type\":\"ram\"}"));
        assert_eq!(c.env_description().bridge.imports, vec!["ale_py".to_string()]);
    }

    #[test]
    fn defaults_fill_in_and_overrides_reach_every_level() {
        let c = TrainConfig::parse(MINIMAL, &[]).unwrap();
        assert_eq!(c.actors, ActorsConfig::default());
        let c = TrainConfig::parse(
            MINIMAL,
            &[
                "seed=7".into(),
                "total_env_steps=5000".into(),
                "impala.lr=3e-4".into(),
                "policy.hidden=[32, 32]".into(),
                "server.auth_token_env=HERD_TOKEN".into(),
            ],
        )
        .unwrap();
        assert_eq!((c.seed, c.total_env_steps, c.impala().lr), (7, 5000, 3e-4));
        assert_eq!(c.policy.hidden, vec![32, 32]);
        assert_eq!(c.server.auth_token_env.as_deref(), Some("HERD_TOKEN"));
        // The resolved TOML parses back to the same config.
        assert_eq!(TrainConfig::parse(&c.to_toml().unwrap(), &[]).unwrap(), c);
    }

    #[test]
    fn unknown_keys_and_bad_values_name_the_key() {
        let e = TrainConfig::parse(MINIMAL, &["impala.gama=0.9".into()]).unwrap_err().to_string();
        assert!(e.contains("gama"), "{e}");
        let e = TrainConfig::parse(&format!("{MINIMAL}bogus = 1\n"), &[]).unwrap_err().to_string();
        assert!(e.contains("bogus"), "{e}");
        let e = TrainConfig::parse(MINIMAL, &["impala.gamma=1.5".into()]).unwrap_err().to_string();
        assert!(e.contains("impala.gamma = 1.5") && e.contains("[0, 1]"), "{e}");
        let e = TrainConfig::parse(MINIMAL, &["env_id=CartPole-v0".into()]).unwrap_err().to_string();
        assert!(e.contains("env_id") && e.contains("CartPole-v1"), "{e}");
        let e = TrainConfig::parse(MINIMAL, &["actors.count=0".into()]).unwrap_err().to_string();
        assert!(e.contains("actors.count = 0"), "{e}");
        assert!(TrainConfig::parse(MINIMAL, &["novalue".into()]).is_err());
    }

    #[test]
    fn every_error_is_reported_in_the_order_of_the_checks() {
        let sets = ["server.keepalive_timeout_seconds=0", "impala.gamma=1.5", "actors.count=0", "ppo.lr=1"];
        let e = TrainConfig::parse(MINIMAL, &sets.map(String::from)).unwrap_err().to_string();
        assert_eq!(
            e,
            "invalid configuration: actors.count = 0: must be in [1, 1024]; \
             [ppo] = present: must be absent with algo = \"impala\"; \
             impala.gamma = 1.5: must be in [0, 1]; \
             server.keepalive_timeout_seconds = 0: must be > 0"
        );
    }

    #[test]
    fn out_of_range_actors_do_not_overflow_ppo_s_transitions_per_iteration() {
        let text = MINIMAL.replace("impala", "ppo");
        let max = u32::MAX;
        let sets = [
            format!("actors.num_envs={max}"),
            format!("actors.unroll_length={max}"),
            format!("ppo.batch_rollouts={max}"),
        ];
        let e = TrainConfig::parse(&text, &sets).unwrap_err().to_string();
        assert!(
            e.contains("actors.num_envs") && e.contains("ppo.batch_rollouts") && !e.contains("minibatches"),
            "{e}"
        );
        let e = TrainConfig::parse(&text, &["ppo.minibatches=4097".into()]).unwrap_err().to_string();
        assert!(
            e.contains("ppo.minibatches = 4097: must be in [1, 2048] (the transitions per iteration)"),
            "{e}"
        );
    }
}
