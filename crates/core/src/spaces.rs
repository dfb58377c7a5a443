//! Observation and action spaces with Gymnasium's meaning: `Discrete(n)` is `{0, …, n−1}` and
//! `Box(low, high, shape)` a float32 box (bounds may be infinite).

use rand::Rng;
use serde::{Deserialize, Serialize};

/// A Gymnasium space.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Space {
    /// `{0, 1, …, n−1}`.
    Discrete {
        /// The number of actions (≥ 1).
        n: usize,
    },
    /// A float32 box; `low` and `high` hold one bound per component (row-major over `shape`).
    Box {
        /// Lower bounds, one per component (may be −∞).
        low: Vec<f32>,
        /// Upper bounds, one per component (may be +∞).
        high: Vec<f32>,
        /// The box's shape; its product is the number of components.
        shape: Vec<usize>,
    },
}

impl Space {
    /// A one-dimensional box with per-component bounds.
    pub fn boxed(low: Vec<f32>, high: Vec<f32>) -> Self {
        debug_assert_eq!(low.len(), high.len());
        let shape = vec![low.len()];
        Space::Box { low, high, shape }
    }

    /// A box of `dim` components that all share the same bounds.
    pub fn uniform_box(low: f32, high: f32, dim: usize) -> Self {
        Self::boxed(vec![low; dim], vec![high; dim])
    }

    /// Number of scalars in one element of the space once flattened (1 for `Discrete`).
    pub fn flat_dim(&self) -> usize {
        match self {
            Space::Discrete { .. } => 1,
            Space::Box { shape, .. } => shape.iter().product(),
        }
    }

    /// Components of one element as a policy input: a `Box` flattened, a `Discrete(n)` one-hot
    /// (n).
    pub fn observation_dim(&self) -> usize {
        match self {
            Space::Discrete { n } => *n,
            Space::Box { shape, .. } => shape.iter().product(),
        }
    }

    /// `Some(n)` for `Discrete(n)`.
    pub fn discrete_n(&self) -> Option<usize> {
        match self {
            Space::Discrete { n } => Some(*n),
            Space::Box { .. } => None,
        }
    }

    /// Whether this is a continuous box.
    pub fn is_continuous(&self) -> bool {
        matches!(self, Space::Box { .. })
    }

    /// Draws a uniform element into `out` (length [`Space::flat_dim`]). Unbounded box components
    /// are drawn from a standard normal, as Gymnasium does.
    pub fn sample_into<R: Rng + ?Sized>(&self, rng: &mut R, out: &mut [f32]) {
        match self {
            Space::Discrete { n } => out[0] = rng.random_range(0..*n) as f32,
            Space::Box { low, high, .. } => {
                for ((o, &l), &h) in out.iter_mut().zip(low).zip(high) {
                    *o = if l.is_finite() && h.is_finite() {
                        rng.random_range(l..=h)
                    } else {
                        rng.sample::<f32, _>(rand_distr::StandardNormal)
                    };
                }
            }
        }
    }
}

impl std::fmt::Display for Space {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Space::Discrete { n } => write!(f, "Discrete({n})"),
            Space::Box { low, high, shape } => write!(f, "Box({low:?}, {high:?}, {shape:?})"),
        }
    }
}
