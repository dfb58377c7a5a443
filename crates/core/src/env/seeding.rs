//! [`Seeding`] and [`EnvRng`]: which generator draws an environment's reset states.
//!
//! herd's environments draw their resets from [`HerdRng`] by default (what training, the
//! checkpoints and every learning figure use). With [`Seeding::Gymnasium`] they draw from
//! NumPy's generator seeded as Gymnasium seeds it ([`NumpyRng`]), so `reset(Some(s))` gives the
//! very state `gym.make(id).reset(seed=s)` gives, and the autoresets that follow continue
//! that stream as Gymnasium's do: a run of herd's environment is then Gymnasium's run, reset
//! for reset and step for step (what the Python package's `herd.make_vec` offers).

use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::pcg64::NumpyRng;
use crate::rng::HerdRng;

/// Which generator an environment's resets come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Seeding {
    /// herd's xoshiro256++ ([`HerdRng`]).
    #[default]
    Herd,
    /// NumPy's PCG64 through `SeedSequence`, as Gymnasium's `np_random(seed)`.
    Gymnasium,
}

/// An environment's reset generator. Serialised untagged, so a `Herd` generator is written
/// exactly as a bare [`HerdRng`] (checkpoints of earlier versions read back unchanged).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum EnvRng {
    /// [`Seeding::Herd`].
    Herd(HerdRng),
    /// [`Seeding::Gymnasium`].
    Numpy(NumpyRng),
}

impl EnvRng {
    /// A generator of kind `seeding` seeded with `seed`.
    pub fn new(seeding: Seeding, seed: u64) -> Self {
        match seeding {
            Seeding::Herd => Self::Herd(HerdRng::seed_from_u64(seed)),
            Seeding::Gymnasium => Self::Numpy(NumpyRng::seed(seed)),
        }
    }

    /// Which kind this is.
    pub fn seeding(&self) -> Seeding {
        match self {
            Self::Herd(_) => Seeding::Herd,
            Self::Numpy(_) => Seeding::Gymnasium,
        }
    }

    /// Reseeds with `seed`, keeping the kind.
    pub fn reseed(&mut self, seed: u64) {
        *self = Self::new(self.seeding(), seed);
    }

    /// A uniform draw on `[low, high)`: `rand`'s for `Herd` (as herd always drew), NumPy's
    /// `Generator.uniform` for `Numpy`.
    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        match self {
            Self::Herd(r) => r.random_range(low..high),
            Self::Numpy(r) => r.uniform(low, high),
        }
    }
}
