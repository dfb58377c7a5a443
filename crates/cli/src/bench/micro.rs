//! `herd bench`: the micro-benchmark harness behind BENCHMARKS.md.
//!
//! Each measurement calibrates an iteration count so that one repeat lasts about
//! `repeat_seconds`, runs `repeats` repeats after a warm-up, and reports the median with the
//! fastest and slowest repeat. Results are printed as a table, or as JSON lines with `--json`:
//! `{"suite", "name", "params", "value", "unit", "min", "max", "repeats"}`.

use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use herd_core::advantage::gae::{GaeInput, GaeOutput, GaeParams, gae};
use herd_core::advantage::vtrace::{VTraceInput, VTraceOutput, VTraceParams, vtrace};
use herd_core::env::vec_env::{Actions, VecEnv};
use herd_core::optim::{Optimizer, OptimizerKind};
use herd_core::policy::{ActBatch, ActorCritic, PolicySpec};
use herd_core::{Space, VectorEnv, env};
use rand::{Rng, SeedableRng};
use serde_json::json;

/// How long and how often to measure.
#[derive(Debug, Clone)]
pub(crate) struct BenchOptions {
    /// Seconds per repeat.
    pub repeat_seconds: f64,
    /// Number of repeats (the median is reported).
    pub repeats: usize,
    /// Print JSON lines instead of a table.
    pub json: bool,
    /// Seeds and presets of the `learning` suite.
    pub learning: super::learning::LearningOptions,
    /// Fleet sizes and trainers of the `intake` suite.
    pub intake: super::intake::IntakeOptions,
    /// The `policy` suite's device (`learner.device`'s names).
    pub device: String,
    /// The `policy` suite's groups of rows to run (`mlp`, `lstm`, `minatar`, `nature`,
    /// `impala_resnet`); empty: all.
    pub only: Vec<String>,
}

impl BenchOptions {
    /// Whether the `policy` suite runs the rows of `group`.
    fn runs(&self, group: &str) -> bool {
        self.only.is_empty() || self.only.iter().any(|g| g == group)
    }
}

/// One result.
#[derive(Debug, Clone)]
pub(crate) struct Measurement {
    pub suite: &'static str,
    pub name: String,
    pub params: serde_json::Value,
    pub value: f64,
    pub min: f64,
    pub max: f64,
    pub unit: &'static str,
    pub repeats: usize,
}

impl Measurement {
    /// A figure measured once per round, reported as the best round (min = max = value).
    pub(crate) fn single(
        suite: &'static str,
        name: &str,
        params: serde_json::Value,
        value: f64,
        unit: &'static str,
        repeats: usize,
    ) -> Self {
        Self { suite, name: name.to_string(), params, value, min: value, max: value, unit, repeats }
    }

    fn print(&self, json: bool) {
        if json {
            let line = json!({
                "suite": self.suite, "name": self.name, "params": self.params, "value": self.value,
                "unit": self.unit, "min": self.min, "max": self.max, "repeats": self.repeats,
            });
            println!("{line}");
        } else {
            println!(
                "{:<10} {:<28} {:<44} {:>14} {:<8} [{} .. {}]",
                self.suite,
                self.name,
                self.params.to_string(),
                fmt_value(self.value),
                self.unit,
                fmt_value(self.min),
                fmt_value(self.max)
            );
        }
    }
}

fn fmt_value(v: f64) -> String {
    if v >= 1e6 {
        format!("{:.2} M", v / 1e6)
    } else if v >= 1e4 {
        format!("{:.1} k", v / 1e3)
    } else if v >= 100.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.2}")
    }
}

/// Seconds per call of `f`: (median, fastest, slowest) over the repeats.
fn time_per_call(opts: &BenchOptions, mut f: impl FnMut() -> Result<()>) -> Result<(f64, f64, f64)> {
    // Warm up and calibrate: double the count until one batch takes a tenth of a repeat.
    let mut iters = 1u64;
    loop {
        let t = Instant::now();
        for _ in 0..iters {
            f()?;
        }
        let dt = t.elapsed().as_secs_f64();
        if dt > opts.repeat_seconds / 10.0 || iters >= 1 << 30 {
            iters = ((iters as f64) * opts.repeat_seconds / dt.max(1e-9)).ceil().max(1.0) as u64;
            break;
        }
        iters *= 2;
    }
    let mut per_call: Vec<f64> = (0..opts.repeats.max(1))
        .map(|_| {
            let t = Instant::now();
            for _ in 0..iters {
                f()?;
            }
            Ok(t.elapsed().as_secs_f64() / iters as f64)
        })
        .collect::<Result<_>>()?;
    per_call.sort_by(f64::total_cmp);
    Ok((per_call[per_call.len() / 2], per_call[0], per_call[per_call.len() - 1]))
}

/// Runs one suite (`envs`, `advantage`, `policy`) and prints its measurements as they come.
pub(crate) fn run_suite(suite: &str, opts: &BenchOptions) -> Result<Vec<Measurement>> {
    let mut out = Vec::new();
    let mut emit = |m: Measurement| {
        m.print(opts.json);
        out.push(m);
    };
    match suite {
        "envs" => bench_envs(opts, &mut emit)?,
        "advantage" => bench_advantage(opts, &mut emit)?,
        "policy" => bench_policy(opts, &mut emit)?,
        "e2e" => bench_e2e(&mut emit)?,
        "intake" => super::intake::bench_intake(&opts.intake, &mut emit)?,
        "learning" => {
            super::learning::bench_learning(&opts.learning, opts.json)?;
        }
        #[cfg(feature = "python")]
        "bridge" => super::bridge::bench_bridge_suite(opts, &mut emit)?,
        #[cfg(not(feature = "python"))]
        "bridge" => anyhow::bail!("the bridge suite needs herd built with `--features python`"),
        other => {
            anyhow::bail!(
                "unknown suite {other:?}; suites: envs, advantage, policy, e2e, intake, learning, bridge"
            )
        }
    }
    Ok(out)
}

/// Vectorised stepping with random actions from a pre-generated pool of 64 action batches
/// (as `../shared/peers/env_steps.py` does), auto-reset included.
fn bench_envs(opts: &BenchOptions, emit: &mut impl FnMut(Measurement)) -> Result<()> {
    const POOL: usize = 64;
    let registry = env::EnvRegistry::builtin();
    // What the actor steps (the registry's vector env: for CartPole the struct-of-arrays
    // `CartPoleVec`), and for CartPole also the generic `VecEnv` it replaces.
    for (id, generic) in
        [("CartPole-v1", false), ("CartPole-v1", true), ("Acrobot-v1", false), ("Pendulum-v1", false)]
    {
        for n in [1usize, 16, 256, 1024] {
            for threads in [1usize, 2] {
                let mut venv: Box<dyn VectorEnv> = if generic {
                    Box::new(VecEnv::make(id, n, 0, threads)?)
                } else {
                    registry.make_vec(id, &env::VecEnvOptions { num_envs: n, seed: 0, threads })?
                };
                let mut rng = rand::rngs::SmallRng::seed_from_u64(12345);
                let space = venv.action_space().clone();
                let (discrete, continuous): (Vec<Vec<i64>>, Vec<Vec<f32>>) = match &space {
                    Space::Discrete { n: k } => (
                        (0..POOL).map(|_| (0..n).map(|_| rng.random_range(0..*k as i64)).collect()).collect(),
                        Vec::new(),
                    ),
                    Space::Box { .. } => {
                        let mut a = vec![0.0f32; n * space.flat_dim()];
                        let pool = (0..POOL)
                            .map(|_| {
                                for row in a.chunks_exact_mut(space.flat_dim()) {
                                    space.sample_into(&mut rng, row);
                                }
                                a.clone()
                            })
                            .collect();
                        (Vec::new(), pool)
                    }
                };
                let mut i = 0usize;
                let (sec, fastest, slowest) = time_per_call(opts, || {
                    i = (i + 1) & (POOL - 1);
                    let actions = if discrete.is_empty() {
                        Actions::Continuous(&continuous[i])
                    } else {
                        Actions::Discrete(&discrete[i])
                    };
                    venv.step(actions).context("step")
                })?;
                let sps = |s: f64| n as f64 / s;
                emit(Measurement {
                    suite: "envs",
                    name: if generic {
                        format!("{id} vec-step, generic VecEnv")
                    } else {
                        format!("{id} vec-step")
                    },
                    params: json!({"env": id, "n": n, "threads": threads, "impl": if generic { "VecEnv" } else { "registry" }}),
                    value: sps(sec),
                    min: sps(slowest),
                    max: sps(fastest),
                    unit: "steps/s",
                    repeats: opts.repeats,
                });
            }
        }
    }
    // MinAtar (native, exact): the games' integer logic and the 10 × 10 × C image.
    for game in herd_core::env::minatar::MinAtarGame::ALL {
        let id = game.id(herd_core::env::minatar::ActionSet::Minimal);
        for n in [1usize, 64, 256] {
            for threads in [1usize, 2] {
                let mut venv = VecEnv::make(id, n, 0, threads)?;
                let mut rng = rand::rngs::SmallRng::seed_from_u64(12345);
                let k = match venv.action_space() {
                    Space::Discrete { n } => *n as i64,
                    Space::Box { .. } => unreachable!("MinAtar acts discretely"),
                };
                let pool: Vec<Vec<i64>> =
                    (0..POOL).map(|_| (0..n).map(|_| rng.random_range(0..k)).collect()).collect();
                let mut i = 0usize;
                let (sec, fastest, slowest) = time_per_call(opts, || {
                    i = (i + 1) & (POOL - 1);
                    venv.step(Actions::Discrete(&pool[i])).context("step")
                })?;
                let sps = |s: f64| n as f64 / s;
                emit(Measurement {
                    suite: "envs",
                    name: format!("{id} vec-step"),
                    params: json!({"env": id, "n": n, "threads": threads}),
                    value: sps(sec),
                    min: sps(slowest),
                    max: sps(fastest),
                    unit: "steps/s",
                    repeats: opts.repeats,
                });
            }
        }
    }
    // Also the single-env API, for reference.
    let mut e = env::make("CartPole-v1", 0)?;
    let mut obs = vec![0.0f32; 4];
    let mut k = 0i64;
    let (sec, fastest, slowest) = time_per_call(opts, || {
        k ^= 1;
        let out = herd_core::Env::step_into(&mut e, herd_core::Action::Discrete(k), &mut obs)?;
        if out.terminated || out.truncated {
            herd_core::Env::reset_into(&mut e, None, &mut obs);
        }
        Ok(())
    })?;
    emit(Measurement {
        suite: "envs",
        name: "CartPole-v1 single-step".into(),
        params: json!({"env": "CartPole-v1", "n": 1, "api": "Env::step_into"}),
        value: 1.0 / sec,
        min: 1.0 / slowest,
        max: 1.0 / fastest,
        unit: "steps/s",
        repeats: opts.repeats,
    });
    Ok(())
}

/// V-trace and GAE on f32 time-major batches with the peers' input distributions.
fn bench_advantage(opts: &BenchOptions, emit: &mut impl FnMut(Measurement)) -> Result<()> {
    // 2048×8 and 128×256 are the shapes; 2048×64 is the peers' second shape.
    for (t, b) in [(2048usize, 8usize), (128, 256), (2048, 64)] {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(0);
        let len = t * b;
        let normal = |rng: &mut rand::rngs::SmallRng| rng.sample::<f32, _>(rand_distr::StandardNormal);
        let rewards: Vec<f32> = (0..len).map(|_| rng.random::<f32>()).collect();
        let values: Vec<f32> = (0..len).map(|_| normal(&mut rng)).collect();
        let dones: Vec<bool> = (0..len).map(|_| rng.random::<f32>() < 0.02).collect();
        let last: Vec<f32> = (0..b).map(|_| normal(&mut rng)).collect();
        let log_rhos: Vec<f32> = (0..len).map(|_| 0.3 * normal(&mut rng)).collect();
        let discounts: Vec<f32> = dones.iter().map(|&d| if d { 0.0 } else { 0.99 }).collect();
        let no_trunc = vec![false; len];
        let zeros = vec![0.0f32; len];

        let mut vt_out = VTraceOutput::<f32>::zeros(t, b);
        let vt_params = VTraceParams::default();
        let vt_in = VTraceInput {
            log_rhos: &log_rhos,
            discounts: &discounts,
            rewards: &rewards,
            values: &values,
            bootstrap_value: &last,
            t,
            b,
        };
        let (sec, lo, hi) = time_per_call(opts, || Ok(vtrace(&vt_in, &vt_params, &mut vt_out)?))?;
        emit(Measurement {
            suite: "advantage",
            name: "vtrace f32".into(),
            params: json!({"T": t, "B": b, "rho_bar": 1.0, "c_bar": 1.0, "lambda": 1.0}),
            value: sec * 1e6,
            min: lo * 1e6,
            max: hi * 1e6,
            unit: "us/call",
            repeats: opts.repeats,
        });

        let mut gae_out = GaeOutput::<f32>::zeros(t, b);
        let gae_params = GaeParams { gamma: 0.99, lambda: 0.95 };
        let gae_in = GaeInput {
            rewards: &rewards,
            values: &values,
            terminated: &dones,
            truncated: &no_trunc,
            terminal_values: &zeros,
            last_value: &last,
            t,
            b,
        };
        let (sec, lo, hi) = time_per_call(opts, || Ok(gae(&gae_in, &gae_params, &mut gae_out)?))?;
        emit(Measurement {
            suite: "advantage",
            name: "gae f32".into(),
            params: json!({"T": t, "B": b, "gamma": 0.99, "lambda": 0.95}),
            value: sec * 1e6,
            min: lo * 1e6,
            max: hi * 1e6,
            unit: "us/call",
            repeats: opts.repeats,
        });
    }
    Ok(())
}

/// GFLOP/s of `macs` multiply-adds (two FLOPs each) done in `seconds`.
fn gflops(macs: f64, seconds: f64) -> f64 {
    2.0 * macs / seconds / 1e9
}

/// The machine's ceiling for the rows of the `policy` suite: a 2048 × 2048 × 2048 f32 matrix
/// product on one thread through Candle (the `gemm` crate, as herd's own products), in GFLOP/s.
fn bench_ceiling(opts: &BenchOptions, emit: &mut impl FnMut(Measurement)) -> Result<f64> {
    let n = 2048usize;
    let a = Tensor::from_vec(
        (0..n * n).map(|i| (i % 17) as f32 * 0.01).collect::<Vec<f32>>(),
        (n, n),
        &Device::Cpu,
    )?;
    let b = Tensor::from_vec(
        (0..n * n).map(|i| (i % 13) as f32 * 0.01).collect::<Vec<f32>>(),
        (n, n),
        &Device::Cpu,
    )?;
    let (sec, lo, hi) = time_per_call(opts, || {
        a.matmul(&b)?;
        Ok(())
    })?;
    let macs = (n * n * n) as f64;
    let peak = gflops(macs, sec);
    emit(Measurement {
        suite: "policy",
        name: "ceiling: f32 gemm 2048³".into(),
        params: json!({"threads": candle_core::utils::get_num_threads(), "gflop_s": round1(peak)}),
        value: peak,
        min: gflops(macs, hi),
        max: gflops(macs, lo),
        unit: "GFLOP/s",
        repeats: opts.repeats,
    });
    Ok(peak)
}

fn round1(x: f64) -> f64 {
    (x * 10.0).round() / 10.0
}

/// A row's `gflop_s` and `of_ceiling` (its GFLOP/s as a fraction of [`bench_ceiling`]'s).
fn rate(macs: f64, seconds: f64, ceiling: f64) -> (f64, f64) {
    let g = gflops(macs, seconds);
    (round1(g), (g / ceiling * 1000.0).round() / 1000.0)
}

/// Multiply-adds of one forward pass of an MLP over `input` features: its hidden layers (two
/// copies for a separate actor and critic) and heads of `heads` outputs in all.
fn mlp_macs(input: usize, hidden: &[usize], heads: usize, copies: usize) -> usize {
    let mut prev = input;
    let mut macs = 0;
    for &h in hidden {
        macs += prev * h;
        prev = h;
    }
    macs * copies + prev * heads
}

/// Forward passes and train steps of CleanRL's 64×64 actor-critic on CartPole shapes.
fn bench_policy(opts: &BenchOptions, emit: &mut impl FnMut(Measurement)) -> Result<()> {
    let device = herd_learner::config::device::open(&opts.device)?;
    let dev = &device;
    let spec = PolicySpec::new(4, Space::Discrete { n: 2 });
    let policy = ActorCritic::new_on(spec.clone(), 0, dev)?;
    let shared = ActorCritic::new_on(PolicySpec { shared_torso: true, ..spec.clone() }, 0, dev)?;
    // As the binaries run: matmuls on one thread (`herd` set it at start-up) and Rayon's
    // global pool, which Candle's convolution and elementwise kernels share, of one thread
    // too. The pool is sized by `RAYON_NUM_THREADS` when something first uses it; built here,
    // its size no longer depends on which kernel of which suite happens to come first.
    // (`herd bench all` may have built it before: `pool_threads` says what it has.)
    let _ = rayon::ThreadPoolBuilder::new().num_threads(1).build_global();
    let matmul_threads = herd_core::policy::matmul_threads();
    let pool_threads = rayon::current_num_threads();
    let ceiling = bench_ceiling(opts, emit)?;
    let mlp_rows = if opts.runs("mlp") { vec![("separate", &policy), ("shared", &shared)] } else { vec![] };
    for (label, p) in mlp_rows {
        let macs = mlp_macs(4, &[64, 64], 3, if label == "separate" { 2 } else { 1 }) as f64;
        for b in [1usize, 16, 256, 1024] {
            let obs: Vec<f32> = (0..b * 4).map(|i| (i % 13) as f32 * 0.05 - 0.3).collect();
            let mut rng = rand::rngs::SmallRng::seed_from_u64(0);
            let mut out = ActBatch::default();
            let (sec, lo, hi) = time_per_call(opts, || Ok(p.act(&obs, &mut rng, false, &mut out)?))?;
            let (g, of) = rate(macs * b as f64, sec, ceiling);
            emit(Measurement {
                suite: "policy",
                name: "act (forward + sample)".into(),
                params: json!({"batch": b, "mlp": "4-64-64-(2+1)", "torso": label, "matmul_threads": matmul_threads, "pool_threads": pool_threads, "device": opts.device, "gflop_s": g, "of_ceiling": of}),
                value: sec * 1e6,
                min: lo * 1e6,
                max: hi * 1e6,
                unit: "us/call",
                repeats: opts.repeats,
            });
        }
    }
    let mlp_batches: &[usize] = if opts.runs("mlp") { &[256, 512, 2048] } else { &[] };
    for &b in mlp_batches {
        let p = ActorCritic::new_on(spec.clone(), 0, dev)?;
        let mut opt = Optimizer::new(OptimizerKind::adam(), p.params())?;
        let obs = Tensor::from_vec(
            (0..b * 4).map(|i| (i % 13) as f32 * 0.05 - 0.3).collect::<Vec<f32>>(),
            (b, 4),
            dev,
        )?;
        let actions = Tensor::from_vec((0..b as u32).map(|i| i % 2).collect::<Vec<u32>>(), b, dev)?;
        let adv = Tensor::from_vec((0..b).map(|i| (i % 7) as f32 - 3.0).collect::<Vec<f32>>(), b, dev)?;
        let target = Tensor::from_vec((0..b).map(|i| (i % 5) as f32).collect::<Vec<f32>>(), b, dev)?;
        let (sec, lo, hi) = time_per_call(opts, || {
            let out = p.forward(&obs)?;
            impala_shaped_step(&p, &mut opt, &out.head, out.value, &actions, &adv, &target)
        })?;
        // A train step is counted as three forward passes (the backward pass two).
        let (g, of) = rate(3.0 * mlp_macs(4, &[64, 64], 3, 2) as f64 * b as f64, sec, ceiling);
        emit(Measurement {
            suite: "policy",
            name: "train step (loss+backward+adam)".into(),
            params: json!({"batch": b, "mlp": "4-64-64-(2+1)", "torso": "separate", "matmul_threads": matmul_threads, "pool_threads": pool_threads, "device": opts.device, "gflop_s": g, "of_ceiling": of}),
            value: sec * 1e6,
            min: lo * 1e6,
            max: hi * 1e6,
            unit: "us/call",
            repeats: opts.repeats,
        });
    }
    if !device.is_cpu() {
        // The LSTM and convolutional policies' fused ops have CPU kernels only.
        return Ok(());
    }
    if opts.runs("lstm") {
        bench_recurrent(opts, ceiling, emit)?;
    }
    bench_conv(opts, ceiling, emit)
}

/// The three convolutional torsos with 128- (MinAtar) or 256-unit (Atari) layers after them and
/// a shared torso, as the presets build them: MinAtar's network on Breakout's 10 × 10 × 4
/// image (HWC bytes), the Nature DQN CNN and the IMPALA ResNet on a stack of four 84 × 84
/// Atari frames (CHW bytes, scaled by 1/255). Acting at batch 1, 16 (the MinAtar presets' actors), 64 and 256 and one train step
/// (IMPALA loss shape, backward, Adam) at batch 256, on byte observations as the learner holds
/// them.
fn bench_conv(opts: &BenchOptions, ceiling: f64, emit: &mut impl FnMut(Measurement)) -> Result<()> {
    use herd_core::observations::Observations;
    use herd_core::policy::{Activation, ConvKind, ConvSpec, ImageLayout};
    let cases = [
        ("minatar", ConvKind::Minatar, vec![10usize, 10, 4], ImageLayout::Hwc, 1.0f32, 128usize, 3usize),
        ("nature", ConvKind::Nature, vec![4, 84, 84], ImageLayout::Chw, 1.0 / 255.0, 512, 6),
        ("impala_resnet", ConvKind::ImpalaResnet, vec![4, 84, 84], ImageLayout::Chw, 1.0 / 255.0, 256, 6),
    ];
    for (label, kind, shape, layout, scale, hidden, n_actions) in cases {
        if !opts.runs(label) {
            continue;
        }
        let dim: usize = shape.iter().product();
        let spec = PolicySpec {
            hidden: vec![hidden],
            activation: Activation::Relu,
            shared_torso: true,
            conv: Some(ConvSpec { kind, shape: shape.clone(), layout, scale }),
            ..PolicySpec::new(dim, Space::Discrete { n: n_actions })
        };
        let conv = spec.conv.as_ref().map(|c| c.macs().and_then(|m| Ok((m, c.features()?)))).transpose()?;
        let (conv_macs, features) = conv.unwrap_or((0, dim));
        let macs = (conv_macs + mlp_macs(features, &[hidden], n_actions + 1, 1)) as f64;
        let p = ActorCritic::new(spec, 0)?;
        let cell = |i: usize| if scale == 1.0 { (i * 7 % 5 == 0) as u8 } else { (i * 37 % 251) as u8 };
        for b in [1usize, 16, 64, 256] {
            let obs: Vec<f32> = (0..b * dim).map(|i| f32::from(cell(i))).collect();
            let mut rng = rand::rngs::SmallRng::seed_from_u64(0);
            let mut out = ActBatch::default();
            let (sec, lo, hi) = time_per_call(opts, || Ok(p.act(&obs, &mut rng, false, &mut out)?))?;
            let (g, of) = rate(macs * b as f64, sec, ceiling);
            emit(Measurement {
                suite: "policy",
                name: "act (forward + sample)".into(),
                params: json!({"batch": b, "conv": label, "shape": shape, "hidden": hidden, "matmul_threads": 1, "gflop_s": g, "of_ceiling": of}),
                value: sec * 1e6,
                min: lo * 1e6,
                max: hi * 1e6,
                unit: "us/call",
                repeats: opts.repeats,
            });
        }
        let b = 256usize;
        let mut opt = Optimizer::new(OptimizerKind::adam(), p.params())?;
        let obs = Observations::from((0..b * dim).map(cell).collect::<Vec<u8>>()).tensor(0..b, dim)?;
        let actions = Tensor::from_vec(
            (0..b as u32).map(|i| i % n_actions as u32).collect::<Vec<u32>>(),
            b,
            &Device::Cpu,
        )?;
        let adv =
            Tensor::from_vec((0..b).map(|i| (i % 7) as f32 - 3.0).collect::<Vec<f32>>(), b, &Device::Cpu)?;
        let target = Tensor::from_vec((0..b).map(|i| (i % 5) as f32).collect::<Vec<f32>>(), b, &Device::Cpu)?;
        let (sec, lo, hi) = time_per_call(opts, || {
            let out = p.forward(&obs)?;
            impala_shaped_step(&p, &mut opt, &out.head, out.value, &actions, &adv, &target)
        })?;
        let (g, of) = rate(3.0 * macs * b as f64, sec, ceiling);
        emit(Measurement {
            suite: "policy",
            name: "train step (loss+backward+adam)".into(),
            params: json!({"batch": b, "conv": label, "shape": shape, "hidden": hidden, "matmul_threads": 1, "gflop_s": g, "of_ceiling": of}),
            value: sec * 1e6,
            min: lo * 1e6,
            max: hi * 1e6,
            unit: "us/call",
            repeats: opts.repeats,
        });
    }
    Ok(())
}

/// One optimiser step on a loss of the IMPALA loss's shape (policy gradient, baseline and
/// entropy terms) from a forward pass's outputs, then Adam.
fn impala_shaped_step(
    p: &ActorCritic,
    opt: &mut Optimizer,
    head: &Tensor,
    value: Tensor,
    actions: &Tensor,
    adv: &Tensor,
    target: &Tensor,
) -> Result<()> {
    let logp = p.log_prob(head, actions)?;
    let pg = (logp * adv)?.mean_all()?.neg()?;
    let vf = (value - target)?.sqr()?.mean_all()?.affine(0.5, 0.0)?;
    let ent = p.entropy(head)?.mean_all()?;
    let loss = ((pg + vf)? - (ent * 0.01)?)?;
    let grads = loss.backward()?;
    opt.step(p.params(), &grads, 1e-4, Some(0.5))?;
    Ok(())
}

/// The LSTM actor-critic (obs 4 → LSTM H → heads, the recurrent presets' shape): one acting
/// step at batch 1, 16 and 256 (the core advanced once), and a train step over B = 256
/// sequences of T = 32 (the unroll with its state resets, the IMPALA loss shape, backward
/// through time, Adam).
fn bench_recurrent(opts: &BenchOptions, ceiling: f64, emit: &mut impl FnMut(Measurement)) -> Result<()> {
    use herd_core::policy::{CoreState, RecurrentKind, RecurrentSpec};
    for hd in [64usize, 128] {
        let spec = PolicySpec {
            hidden: vec![],
            recurrent: Some(RecurrentSpec { kind: RecurrentKind::Lstm, hidden: hd }),
            ..PolicySpec::new(4, Space::Discrete { n: 2 })
        };
        let p = ActorCritic::new(spec, 0)?;
        let arch = format!("4-lstm{hd}-(2+1)");
        // Per step: the input and recurrent products of the four gates, and the heads.
        let macs = (4 * hd * (4 + hd) + hd * 3) as f64;
        for b in [1usize, 16, 256] {
            let obs: Vec<f32> = (0..b * 4).map(|i| (i % 13) as f32 * 0.05 - 0.3).collect();
            let mut rng = rand::rngs::SmallRng::seed_from_u64(0);
            let mut out = ActBatch::default();
            let (sec, lo, hi) = time_per_call(opts, || Ok(p.act(&obs, &mut rng, false, &mut out)?))?;
            let (g, of) = rate(macs * b as f64, sec, ceiling);
            emit(Measurement {
                suite: "policy",
                name: "act (forward + sample)".into(),
                params: json!({"batch": b, "mlp": arch, "torso": "lstm", "matmul_threads": 1, "gflop_s": g, "of_ceiling": of}),
                value: sec * 1e6,
                min: lo * 1e6,
                max: hi * 1e6,
                unit: "us/call",
                repeats: opts.repeats,
            });
        }
        let (t, b) = (32usize, 256usize);
        let n = t * b;
        let mut opt = Optimizer::new(OptimizerKind::adam(), p.params())?;
        let obs = Tensor::from_vec(
            (0..n * 4).map(|i| (i % 13) as f32 * 0.05 - 0.3).collect::<Vec<f32>>(),
            (n, 4),
            &Device::Cpu,
        )?;
        // About one episode end per 20 steps, as CartPole's early episodes have.
        let starts: Vec<bool> = (0..n).map(|i| i >= b && (i * 7919) % 20 == 0).collect();
        let initial = CoreState::zeros(b, hd);
        let actions = Tensor::from_vec((0..n as u32).map(|i| i % 2).collect::<Vec<u32>>(), n, &Device::Cpu)?;
        let adv =
            Tensor::from_vec((0..n).map(|i| (i % 7) as f32 - 3.0).collect::<Vec<f32>>(), n, &Device::Cpu)?;
        let target = Tensor::from_vec((0..n).map(|i| (i % 5) as f32).collect::<Vec<f32>>(), n, &Device::Cpu)?;
        let (sec, lo, hi) = time_per_call(opts, || {
            let out = p.forward_sequence(&obs, &initial, &starts)?;
            impala_shaped_step(&p, &mut opt, &out.head, out.value, &actions, &adv, &target)
        })?;
        let (g, of) = rate(3.0 * macs * n as f64, sec, ceiling);
        emit(Measurement {
            suite: "policy",
            name: "train step (unroll+loss+backward+adam)".into(),
            params: json!({"batch": b, "T": t, "mlp": arch, "torso": "lstm", "matmul_threads": 1, "gflop_s": g, "of_ceiling": of}),
            value: sec * 1e6,
            min: lo * 1e6,
            max: hi * 1e6,
            unit: "us/call",
            repeats: opts.repeats,
        });
    }
    Ok(())
}

/// End to end: `herd train` on the default CartPole preset (learner and actors as separate
/// processes over gRPC on loopback) for seeds 1–5; medians of the training SPS, the learner's
/// seconds and env steps to solve, and the wall seconds of the whole command.
fn bench_e2e(emit: &mut impl FnMut(Measurement)) -> Result<()> {
    let exe = std::env::current_exe()?;
    let config = std::path::Path::new("configs/cartpole-impala.toml");
    anyhow::ensure!(
        config.exists(),
        "run `herd bench e2e` from the repository root (needs {})",
        config.display()
    );
    let (mut sps, mut solve_s, mut solve_steps, mut wall) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut solved = 0;
    let seeds = 1..=5u64;
    for seed in seeds.clone() {
        let dir = std::env::temp_dir().join(format!("herd-bench-e2e-{}-{seed}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let t = Instant::now();
        let out = std::process::Command::new(&exe)
            .args(["train", "configs/cartpole-impala.toml", "--quiet", "--set"])
            .arg(format!("seed={seed}"))
            .arg("--run-dir")
            .arg(&dir)
            .stderr(std::process::Stdio::null())
            .output()?;
        wall.push(t.elapsed().as_secs_f64());
        let summary: herd_learner::run::Summary =
            serde_json::from_slice(&std::fs::read(dir.join("summary.json")).with_context(|| {
                format!("seed {seed}: no summary ({})", String::from_utf8_lossy(&out.stdout))
            })?)?;
        sps.push(summary.sps);
        if let (Some(s), Some(n)) = (summary.solved_at_seconds, summary.solved_at_env_steps) {
            solved += 1;
            solve_s.push(s);
            solve_steps.push(n as f64);
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
    let stats = |mut v: Vec<f64>| -> (f64, f64, f64) {
        if v.is_empty() {
            return (f64::NAN, f64::NAN, f64::NAN);
        }
        v.sort_by(f64::total_cmp);
        (v[v.len() / 2], v[0], v[v.len() - 1])
    };
    let params = json!({"config": "configs/cartpole-impala.toml", "seeds": "1-5", "solved": solved});
    for (name, unit, v) in [
        ("train sps (learner, end to end)", "steps/s", sps),
        ("seconds to solve (learner clock)", "s", solve_s),
        ("env steps to solve", "steps", solve_steps),
        ("herd train wall seconds (whole command)", "s", wall),
    ] {
        let (median, min, max) = stats(v);
        emit(Measurement {
            suite: "e2e",
            name: name.into(),
            params: params.clone(),
            value: median,
            min,
            max,
            unit,
            repeats: 5,
        });
    }
    Ok(())
}
