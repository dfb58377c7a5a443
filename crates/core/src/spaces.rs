//! Observation and action spaces with Gymnasium's meaning: `Discrete(n)` is `{0, …, n−1}` and
//! `Box(low, high, shape)` a float32 box (bounds may be infinite).

use rand::Rng;
use serde::{Deserialize, Serialize};

/// A Gymnasium space. In a config file, a `Box`'s `low` and `high` may each be one number for
/// every component (`{ kind = "box", low = 0.0, high = 1.0, shape = [10, 10, 4] }`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", try_from = "SpaceRepr", into = "SpaceRepr")]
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

/// A bound as written: one number for every component, or one per component.
#[derive(Serialize, Deserialize)]
#[serde(untagged)]
enum Bound {
    One(f32),
    Each(Vec<f32>),
}

/// What [`Space`] is read from (bounds may be broadcast), checked by `TryFrom`, and written as
/// (bounds shared by every one of several components as one number).
#[derive(Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
enum SpaceRepr {
    Discrete { n: usize },
    Box { low: Bound, high: Bound, shape: Vec<usize> },
}

impl From<Space> for SpaceRepr {
    fn from(s: Space) -> Self {
        let bound = |b: Vec<f32>| match b.as_slice() {
            [first, rest @ ..] if !rest.is_empty() && rest.iter().all(|x| x.to_bits() == first.to_bits()) => {
                Bound::One(*first)
            }
            _ => Bound::Each(b),
        };
        match s {
            Space::Discrete { n } => SpaceRepr::Discrete { n },
            Space::Box { low, high, shape } => SpaceRepr::Box { low: bound(low), high: bound(high), shape },
        }
    }
}

impl TryFrom<SpaceRepr> for Space {
    type Error = String;
    fn try_from(r: SpaceRepr) -> Result<Self, String> {
        match r {
            SpaceRepr::Discrete { n: 0 } => Err("Discrete(0): a discrete space needs n >= 1".into()),
            SpaceRepr::Discrete { n } => Ok(Space::Discrete { n }),
            SpaceRepr::Box { low, high, shape } => {
                let n: usize = shape.iter().product();
                let expand = |b: Bound, name: &str| match b {
                    Bound::One(v) => Ok(vec![v; n]),
                    Bound::Each(v) if v.len() == n => Ok(v),
                    Bound::Each(v) => Err(format!(
                        "a Box of shape {shape:?} needs {n} {name} bounds (or one), got {}",
                        v.len()
                    )),
                };
                let (low, high) = (expand(low, "low")?, expand(high, "high")?);
                if let Some(i) = (0..n).find(|&i| low[i].is_nan() || high[i].is_nan() || low[i] > high[i]) {
                    return Err(format!("Box bound {i}: low {} > high {} (or NaN)", low[i], high[i]));
                }
                Ok(Space::Box { low, high, shape })
            }
        }
    }
}

impl std::fmt::Display for Space {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Space::Discrete { n } => write!(f, "Discrete({n})"),
            Space::Box { low, high, shape } => {
                write!(f, "Box({}, {}, {shape:?})", BoundsDisplay(low), BoundsDisplay(high))
            }
        }
    }
}

/// Up to eight bounds as a list; more as one number where they are all equal, else summarised.
struct BoundsDisplay<'a>(&'a [f32]);

impl std::fmt::Display for BoundsDisplay<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0 {
            b if b.len() <= 8 => write!(f, "{b:?}"),
            [first, rest @ ..] if rest.iter().all(|x| x == first) => write!(f, "{first:?}"),
            b => write!(f, "[{:?}, {:?}, …, {:?}] ({} bounds)", b[0], b[1], b[b.len() - 1], b.len()),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn config_spaces_broadcast_scalar_bounds_and_reject_bad_ones() {
        let s: Space = toml::from_str("kind = \"box\"\nlow = 0.0\nhigh = 1.0\nshape = [2, 3]").unwrap();
        assert_eq!(s, Space::Box { low: vec![0.0; 6], high: vec![1.0; 6], shape: vec![2, 3] });
        assert_eq!(s.observation_dim(), 6);
        let s: Space =
            toml::from_str("kind = \"box\"\nlow = [-1.0, -inf]\nhigh = [1.0, inf]\nshape = [2]").unwrap();
        assert_eq!(s.to_string(), "Box([-1.0, -inf], [1.0, inf], [2])");
        let d: Space = toml::from_str("kind = \"discrete\"\nn = 3").unwrap();
        assert_eq!((d.observation_dim(), d.flat_dim()), (3, 1));
        for bad in [
            "kind = \"box\"\nlow = [0.0]\nhigh = 1.0\nshape = [2]",
            "kind = \"box\"\nlow = 2.0\nhigh = 1.0\nshape = [2]",
            "kind = \"discrete\"\nn = 0",
            "kind = \"dict\"",
        ] {
            assert!(toml::from_str::<Space>(bad).is_err(), "{bad}");
        }
        // Serialised spaces read back (JSON, as in checkpoints); shared bounds are written once.
        let cartpole =
            Space::boxed(vec![-4.8, -f32::MAX, -0.42, -f32::MAX], vec![4.8, f32::MAX, 0.42, f32::MAX]);
        let json = serde_json::to_string(&cartpole).unwrap();
        assert_eq!(serde_json::from_str::<Space>(&json).unwrap(), cartpole);
        let uniform = Space::Box { low: vec![0.0; 6], high: vec![1.0; 6], shape: vec![2, 3] };
        let json = serde_json::to_string(&uniform).unwrap();
        assert_eq!(json, r#"{"kind":"box","low":0.0,"high":1.0,"shape":[2,3]}"#);
        assert_eq!(serde_json::from_str::<Space>(&json).unwrap(), uniform);
        let big = Space::uniform_box(0.0, 255.0, 100);
        assert_eq!(big.to_string(), "Box(0.0, 255.0, [100])");
    }
}
