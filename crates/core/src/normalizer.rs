//! Running normalisers for observations and rewards, as Stable-Baselines3's `VecNormalize`.
//!
//! [`RunningMeanStd`] merges batch moments with Chan et al.'s parallel algorithm (1979), the
//! same update as SB3's `RunningMeanStd` (initial count 1e-4). [`RewardNormalizer`] scales
//! rewards by the running standard deviation of the discounted return, without centring them,
//! as SB3 does. Both are saved with the policy so evaluation sees what training saw.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};

use crate::{HerdError, Result};

/// Added to the variance before taking its square root (SB3's `epsilon`).
pub const NORM_EPS: f64 = 1e-8;
/// The initial pseudo-count, so that the first batch dominates (SB3's `epsilon=1e-4`).
const INITIAL_COUNT: f64 = 1e-4;

/// Per-component running mean and (population) variance.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunningMeanStd {
    /// Running mean per component.
    pub mean: Vec<f64>,
    /// Running population variance per component.
    pub var: Vec<f64>,
    /// Number of samples merged (plus the initial pseudo-count).
    pub count: f64,
    /// Normalised values are clipped to `±clip` (SB3's `clip_obs`, 10 by default).
    pub clip: f64,
}

impl RunningMeanStd {
    /// Statistics for `dim` components: mean 0, variance 1.
    pub fn new(dim: usize, clip: f64) -> Self {
        Self { mean: vec![0.0; dim], var: vec![1.0; dim], count: INITIAL_COUNT, clip }
    }

    /// Number of components.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Merges a row-major `[n × dim]` batch.
    pub fn update(&mut self, batch: &[f32]) -> Result<()> {
        let d = self.dim();
        if d == 0 || !batch.len().is_multiple_of(d) {
            return Err(HerdError::shape(
                "RunningMeanStd::update",
                format!("batch of {} values is not a whole number of rows of {d}", batch.len()),
            ));
        }
        let n = batch.len() / d;
        if n == 0 {
            return Ok(());
        }
        let mut bmean = vec![0.0f64; d];
        for row in batch.chunks_exact(d) {
            bmean.iter_mut().zip(row).for_each(|(m, &x)| *m += x as f64);
        }
        bmean.iter_mut().for_each(|m| *m /= n as f64);
        let mut bvar = vec![0.0f64; d];
        for row in batch.chunks_exact(d) {
            bvar.iter_mut().zip(row).zip(&bmean).for_each(|((v, &x), m)| *v += (x as f64 - m).powi(2));
        }
        bvar.iter_mut().for_each(|v| *v /= n as f64);
        self.merge(&bmean, &bvar, n as f64);
        Ok(())
    }

    /// Merges batch moments (`mean`, population `var`, `count` samples).
    pub fn merge(&mut self, bmean: &[f64], bvar: &[f64], bcount: f64) {
        let tot = self.count + bcount;
        for ((m, v), (&bm, &bv)) in self.mean.iter_mut().zip(self.var.iter_mut()).zip(bmean.iter().zip(bvar))
        {
            let delta = bm - *m;
            let m2 = *v * self.count + bv * bcount + delta * delta * self.count * bcount / tot;
            *m += delta * bcount / tot;
            *v = m2 / tot;
        }
        self.count = tot;
    }

    /// Normalises a row-major batch in place: `clip((x − mean)/√(var + ε))`.
    pub fn normalize_in_place(&self, batch: &mut [f32]) {
        let d = self.dim();
        let scale: Vec<f64> = self.var.iter().map(|v| 1.0 / (v + NORM_EPS).sqrt()).collect();
        for row in batch.chunks_exact_mut(d) {
            for ((x, m), s) in row.iter_mut().zip(&self.mean).zip(&scale) {
                *x = ((*x as f64 - m) * s).clamp(-self.clip, self.clip) as f32;
            }
        }
    }

    /// The statistics as tensors `{prefix}.mean`, `{prefix}.var`, `{prefix}.count_clip`.
    pub fn to_tensors(&self, prefix: &str) -> Result<Vec<(String, Tensor)>> {
        Ok(vec![
            (format!("{prefix}.mean"), vector_f64(&self.mean)?),
            (format!("{prefix}.var"), vector_f64(&self.var)?),
            (format!("{prefix}.count_clip"), vector_f64(&[self.count, self.clip])?),
        ])
    }

    /// Reads statistics written by [`RunningMeanStd::to_tensors`]; `None` if absent.
    pub fn from_tensors(t: &HashMap<String, Tensor>, prefix: &str, source: &str) -> Result<Option<Self>> {
        let get = |k: &str| -> Result<Option<Vec<f64>>> {
            t.get(&format!("{prefix}.{k}")).map(|x| x.to_vec1::<f64>()).transpose().map_err(Into::into)
        };
        match (get("mean")?, get("var")?, get("count_clip")?) {
            (None, None, None) => Ok(None),
            (Some(mean), Some(var), Some(cc)) if mean.len() == var.len() && cc.len() == 2 => {
                Ok(Some(Self { mean, var, count: cc[0], clip: cc[1] }))
            }
            _ => Err(HerdError::format(source, format!("incomplete or inconsistent {prefix} statistics"))),
        }
    }
}

/// Scales rewards by the running std of each environment's discounted return.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RewardNormalizer {
    /// Statistics of the discounted return (one component).
    pub stats: RunningMeanStd,
    /// Discount of the return whose spread is tracked.
    pub gamma: f64,
    /// Running discounted return per environment.
    returns: Vec<f64>,
}

impl RewardNormalizer {
    /// A normaliser for `num_envs` environments; scaled rewards are clipped to `±clip`.
    pub fn new(num_envs: usize, gamma: f64, clip: f64) -> Self {
        Self { stats: RunningMeanStd::new(1, clip), gamma, returns: vec![0.0; num_envs] }
    }

    /// Updates the statistics with one step of rewards and episode ends, and scales the
    /// rewards in place.
    pub fn update_and_scale(&mut self, rewards: &mut [f32], dones: &[bool]) -> Result<()> {
        if rewards.len() != self.returns.len() || dones.len() != rewards.len() {
            return Err(HerdError::shape(
                "RewardNormalizer::update_and_scale",
                format!("{} rewards, {} dones for {} envs", rewards.len(), dones.len(), self.returns.len()),
            ));
        }
        let n = rewards.len() as f64;
        for (ret, &r) in self.returns.iter_mut().zip(rewards.iter()) {
            *ret = *ret * self.gamma + r as f64;
        }
        let mean = self.returns.iter().sum::<f64>() / n;
        let var = self.returns.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        self.stats.merge(&[mean], &[var], n);
        self.scale(rewards);
        for (ret, &d) in self.returns.iter_mut().zip(dones) {
            if d {
                *ret = 0.0;
            }
        }
        Ok(())
    }

    /// Scales rewards by the current statistics without updating them.
    pub fn scale(&self, rewards: &mut [f32]) {
        let s = 1.0 / (self.stats.var[0] + NORM_EPS).sqrt();
        let c = self.stats.clip;
        rewards.iter_mut().for_each(|r| *r = (*r as f64 * s).clamp(-c, c) as f32);
    }
}

/// A 1-D f64 tensor on the CPU (how the statistics are stored beside the policy's tensors).
fn vector_f64(data: &[f64]) -> Result<Tensor> {
    Ok(Tensor::from_slice(data, data.len(), &Device::Cpu)?.to_dtype(DType::F64)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merged_batches_equal_one_batch() {
        let data: Vec<f32> = (0..60).map(|i| ((i * 37) % 11) as f32 - 3.5).collect();
        let mut one = RunningMeanStd::new(3, 10.0);
        one.update(&data).unwrap();
        let mut two = RunningMeanStd::new(3, 10.0);
        two.update(&data[..21]).unwrap();
        two.update(&data[21..]).unwrap();
        for c in 0..3 {
            let col: Vec<f64> = data.iter().skip(c).step_by(3).map(|&x| x as f64).collect();
            let m = col.iter().sum::<f64>() / col.len() as f64;
            let v = col.iter().map(|x| (x - m).powi(2)).sum::<f64>() / col.len() as f64;
            // The 1e-4 pseudo-count biases the moments by about 1e-4 / 20 relative.
            assert!((one.mean[c] - m).abs() < 1e-4 && (one.var[c] - v).abs() < 1e-3 * v.max(1.0));
            assert!((one.mean[c] - two.mean[c]).abs() < 1e-12);
            assert!((one.var[c] - two.var[c]).abs() < 1e-12);
        }
    }

    #[test]
    fn ragged_batch_is_an_error() {
        let mut s = RunningMeanStd::new(3, 10.0);
        assert!(s.update(&[1.0, 2.0]).is_err());
    }

    #[test]
    fn normalised_values_are_clipped() {
        let mut s = RunningMeanStd::new(1, 5.0);
        s.update(&[0.0, 1.0, 0.0, 1.0]).unwrap();
        let mut x = [100.0f32, -100.0, 0.5];
        s.normalize_in_place(&mut x);
        assert_eq!(x[0], 5.0);
        assert_eq!(x[1], -5.0);
        assert!(x[2].abs() < 1e-3);
    }
}
