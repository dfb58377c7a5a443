//! Temporally correlated exploration noise for continuous actions.
//!
//! Independent ("white") Gaussian noise per step averages itself away over a few steps, so a
//! policy that must push one way for a long time to see any reward — MountainCarContinuous,
//! where the car has to rock back and forth for hundreds of steps — practically never finds
//! it. Eberhard, Hollenstein, Pinneri & Martius (ICLR 2023, "Pink Noise Is All You Need:
//! Colored Noise Exploration in Deep Reinforcement Learning") show that replacing the white
//! ε of an off-policy agent (SAC, TD3, MPO) with pink noise, whose power spectral density
//! falls as 1/f, solves such tasks and costs nothing elsewhere; they recommend it as the
//! default.
//!
//! [`PinkNoise`] generates it online, O(K) per sample and without allocation, as a sum of K
//! independent AR(1) (discretised Ornstein–Uhlenbeck) processes with time constants
//! τ_k = 2^k steps, k = 0..K, each of stationary variance 1/K: a Lorentzian per octave with
//! equal power per octave, whose sum has S(f) ∝ 1/f for 1/τ_max ≪ f ≪ 1 (the "sum of
//! relaxation processes" construction of 1/f noise; e.g. Kasdin 1995, Proc. IEEE 83(5)). Every
//! state starts in its stationary distribution, so each sample is exactly N(0, 1) and its
//! autocorrelation at lag L is exactly (1/K)·Σ_k ρ_k^L with ρ_k = exp(−1/τ_k). The paper draws
//! whole episodes at once by FFT (Timmer & König 1995); this streaming form needs no episode
//! length, and its state is small and serialisable, so deterministic resume stays exact.

use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// The noise an actor draws a stochastic continuous policy's ε from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionNoise {
    /// Independent N(0, 1) per step (SAC's paper).
    #[default]
    White,
    /// 1/f noise, N(0, 1) per step, correlated over up to ~2^(K−1) steps ([`PinkNoise`]).
    Pink,
}

impl std::fmt::Display for ActionNoise {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::White => "white",
            Self::Pink => "pink",
        })
    }
}

/// Octaves of [`PinkNoise`] by default: time constants 1, 2, …, 512 steps — correlations over
/// about one MountainCarContinuous episode (999 steps), which is the episode-length sequence
/// the paper draws.
pub const DEFAULT_OCTAVES: usize = 10;

/// `n` independent streams of pink Gaussian noise (one per environment and action dimension).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PinkNoise {
    /// Streams.
    n: usize,
    /// ρ_k = exp(−2^−k).
    rho: Vec<f64>,
    /// Innovation scales √((1 − ρ_k²)/K).
    sigma: Vec<f64>,
    /// Stream-major `[n × K]` AR(1) states.
    state: Vec<f64>,
    /// The last samples, one per stream.
    out: Vec<f64>,
}

impl PinkNoise {
    /// `n` streams of `octaves` (≥ 1) octaves, each state drawn from its stationary law.
    pub fn new<R: Rng + ?Sized>(n: usize, octaves: usize, rng: &mut R) -> Self {
        let k = octaves.max(1);
        let rho: Vec<f64> = (0..k).map(|i| (-(0.5f64).powi(i as i32)).exp()).collect();
        let sigma = rho.iter().map(|r| ((1.0 - r * r) / k as f64).sqrt()).collect();
        let sd = (1.0 / k as f64).sqrt();
        let state = (0..n * k).map(|_| sd * rng.sample::<f64, _>(StandardNormal)).collect();
        Self { n, rho, sigma, state, out: vec![0.0; n] }
    }

    /// Number of streams.
    pub fn len(&self) -> usize {
        self.n
    }

    /// True when there are no streams.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Autocorrelation of every stream at lag `lag`: (1/K)·Σ_k ρ_k^lag.
    pub fn autocorrelation(&self, lag: u32) -> f64 {
        self.rho.iter().map(|r| r.powi(lag as i32)).sum::<f64>() / self.rho.len() as f64
    }

    /// Advances every stream one step and returns the new samples (each N(0, 1)).
    pub fn next<R: Rng + ?Sized>(&mut self, rng: &mut R) -> &[f64] {
        let k = self.rho.len();
        for (x, out) in self.state.chunks_exact_mut(k).zip(&mut self.out) {
            let mut sum = 0.0;
            for ((s, r), sig) in x.iter_mut().zip(&self.rho).zip(&self.sigma) {
                *s = r * *s + sig * rng.sample::<f64, _>(StandardNormal);
                sum += *s;
            }
            *out = sum;
        }
        &self.out
    }
}

/// The standard normal CDF Φ(x) = ½·erfc(−x/√2): maps an N(0, 1) sample to a U(0, 1) one, so
/// a random warm-up driven by pink noise stays uniform in the action box at every step.
pub fn normal_cdf(x: f64) -> f64 {
    0.5 * libm::erfc(-x / std::f64::consts::SQRT_2)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::HerdRng;
    use rand::SeedableRng;

    fn series(streams: usize, len: usize, seed: u64) -> Vec<Vec<f64>> {
        let mut rng = HerdRng::seed_from_u64(seed);
        let mut p = PinkNoise::new(streams, DEFAULT_OCTAVES, &mut rng);
        let mut out = vec![Vec::with_capacity(len); streams];
        for _ in 0..len {
            for (o, &x) in out.iter_mut().zip(p.next(&mut rng)) {
                o.push(x);
            }
        }
        out
    }

    #[test]
    fn samples_are_standard_normal_and_autocorrelated_as_designed() {
        let s = series(64, 4096, 7);
        let all: Vec<f64> = s.iter().flatten().copied().collect();
        let n = all.len() as f64;
        let mean = all.iter().sum::<f64>() / n;
        let var = all.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
        // Correlated samples: the standard errors are several times the iid ones.
        assert!(mean.abs() < 0.05, "mean {mean}");
        assert!((var - 1.0).abs() < 0.08, "variance {var}");
        let p = PinkNoise::new(1, DEFAULT_OCTAVES, &mut HerdRng::seed_from_u64(0));
        for lag in [1u32, 4, 16, 64] {
            let l = lag as usize;
            let c = s
                .iter()
                .map(|x| x.windows(l + 1).map(|w| w[0] * w[l]).sum::<f64>() / (x.len() - l) as f64)
                .sum::<f64>()
                / s.len() as f64;
            let want = p.autocorrelation(lag);
            assert!((c - want).abs() < 0.06, "lag {lag}: {c} vs {want}");
        }
        // White noise would have ~0 at lag 1; pink stays strongly correlated.
        assert!(p.autocorrelation(1) > 0.8 && p.autocorrelation(64) > 0.25);
    }

    #[test]
    fn power_spectrum_falls_as_one_over_f() {
        // Averaged periodogram at frequencies 2^j / 4096, j = 3..=9 (periods 512 down to 8 steps),
        // by a direct DFT; the least-squares slope of log S against log f should be about −1
        // (white noise: 0; Brownian: −2).
        let len = 4096;
        let s = series(32, len, 11);
        let mut pts = Vec::new();
        for j in 3..=9 {
            let f = (1u32 << j) as f64 / len as f64;
            let mut power = 0.0;
            for x in &s {
                let (mut re, mut im) = (0.0, 0.0);
                for (t, v) in x.iter().enumerate() {
                    let ph = 2.0 * std::f64::consts::PI * f * t as f64;
                    re += v * ph.cos();
                    im -= v * ph.sin();
                }
                power += (re * re + im * im) / len as f64;
            }
            pts.push((f.ln(), (power / s.len() as f64).ln()));
        }
        let m = pts.len() as f64;
        let (mx, my) = (pts.iter().map(|p| p.0).sum::<f64>() / m, pts.iter().map(|p| p.1).sum::<f64>() / m);
        let slope = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum::<f64>()
            / pts.iter().map(|p| (p.0 - mx) * (p.0 - mx)).sum::<f64>();
        assert!((-1.25..=-0.75).contains(&slope), "spectral slope {slope}");
    }

    #[test]
    fn state_round_trips_and_continues_identically() {
        let mut rng = HerdRng::seed_from_u64(3);
        let mut p = PinkNoise::new(3, 4, &mut rng);
        p.next(&mut rng);
        let json = serde_json::to_string(&(&p, &rng)).unwrap();
        let (mut q, mut rng2): (PinkNoise, HerdRng) = serde_json::from_str(&json).unwrap();
        for _ in 0..10 {
            assert_eq!(p.next(&mut rng).to_vec(), q.next(&mut rng2).to_vec());
        }
    }

    #[test]
    fn normal_cdf_matches_known_values() {
        // Φ(0) = 0.5, Φ(1) = 0.841344746…, Φ(−1.959963985) = 0.025.
        assert!((normal_cdf(0.0) - 0.5).abs() < 1e-15);
        assert!((normal_cdf(1.0) - 0.841_344_746_068_543).abs() < 1e-12);
        assert!((normal_cdf(-1.959_963_984_540_054) - 0.025).abs() < 1e-12);
    }
}
