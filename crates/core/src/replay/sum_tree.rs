//! The sum tree behind proportional prioritized replay: O(log n) priority updates, total mass,
//! minimum and prefix-sum search over a fixed number of leaves.
//!
//! Schaul et al. 2016, "Prioritized Experience Replay" (ICLR), Appendix B.2.1: "a 'sum-tree'
//! data structure, where every node is the sum of its children, with the priorities as the
//! leaf nodes". Sampling with probability p_i / Σ_k p_k is a search for the leaf whose
//! cumulative-sum interval contains a uniform mass in [0, Σ p). A companion min-tree gives
//! min_i p_i, which normalises the importance-sampling weights by their maximum (§3.4).

use crate::{HerdError, Result};

const OP_SET: &str = "SumTree::set";
const OP_NEW: &str = "SumTree::new";

/// A binary sum tree (and min-tree) over `len` non-negative, finite f64 leaves.
///
/// Layout: the leaf count is padded to a power of two `P`; both trees are flat arrays of
/// `2P` nodes with the root at 1, the children of node k at 2k and 2k + 1 and leaf i at
/// `P + i` (slot 0 is unused). Padding leaves hold 0 in the sum tree and +∞ in the min-tree,
/// so they carry no mass and never win a minimum.
///
/// An update recomputes every ancestor as `left + right` rather than adding a delta, so no
/// round-off drifts into the sums over millions of updates, and each internal node is a pure
/// function of the leaves: a tree rebuilt from its leaves ([`SumTree::from_leaves`]) is
/// bit-identical to the one that was updated leaf by leaf. Nothing allocates after
/// construction.
#[derive(Debug, Clone, PartialEq)]
pub struct SumTree {
    /// Number of real leaves.
    len: usize,
    /// `P`, the padded leaf count (a power of two ≥ `len`).
    leaves: usize,
    /// `[2P]` subtree sums.
    sum: Vec<f64>,
    /// `[2P]` subtree minima over leaves that have been set; +∞ where none has.
    min: Vec<f64>,
}

impl SumTree {
    /// A tree of `len` leaves, all zero and unset (so [`SumTree::min`] is `None`).
    ///
    /// Errors: [`HerdError::InvalidParameter`] for `len = 0` or a `len` whose padded tree does
    /// not fit in memory.
    pub fn new(len: usize) -> Result<Self> {
        let invalid = |allowed| HerdError::InvalidParameter {
            op: OP_NEW,
            name: "len",
            value: len.to_string(),
            allowed,
        };
        if len == 0 {
            return Err(invalid("len ≥ 1"));
        }
        let leaves = len.checked_next_power_of_two().ok_or_else(|| invalid("a tree that fits in memory"))?;
        let nodes = leaves.checked_mul(2).ok_or_else(|| invalid("a tree that fits in memory"))?;
        let alloc = |fill: f64| -> Result<Vec<f64>> {
            let mut v = Vec::new();
            v.try_reserve_exact(nodes).map_err(|_| invalid("a tree that fits in memory"))?;
            v.resize(nodes, fill);
            Ok(v)
        };
        Ok(SumTree { len, leaves, sum: alloc(0.0)?, min: alloc(f64::INFINITY)? })
    }

    /// A tree whose first `priorities.len()` leaves are set to `priorities` (the rest zero and
    /// unset), built bottom-up in O(len). Equal, node for node, to [`SumTree::new`] followed by
    /// [`SumTree::set`] of each leaf in any order.
    ///
    /// Errors: as [`SumTree::new`]; [`HerdError::Shape`] if there are more priorities than
    /// leaves; [`HerdError::InvalidParameter`] if one is negative or not finite.
    pub fn from_leaves(len: usize, priorities: &[f64]) -> Result<Self> {
        let mut tree = SumTree::new(len)?;
        if priorities.len() > len {
            return Err(HerdError::shape(
                "SumTree::from_leaves",
                format!("{} priorities for a tree of {len} leaves", priorities.len()),
            ));
        }
        for (i, &p) in priorities.iter().enumerate() {
            check_priority(i, p)?;
            tree.sum[tree.leaves + i] = p;
            tree.min[tree.leaves + i] = p;
        }
        for k in (1..tree.leaves).rev() {
            tree.sum[k] = tree.sum[2 * k] + tree.sum[2 * k + 1];
            tree.min[k] = tree.min[2 * k].min(tree.min[2 * k + 1]);
        }
        Ok(tree)
    }

    /// Number of leaves (the capacity asked for, not the padded size).
    pub fn len(&self) -> usize {
        self.len
    }

    /// Always false: a tree has at least one leaf.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Sets leaf `i` to priority `p` in O(log n).
    ///
    /// Errors: [`HerdError::InvalidParameter`] if `i ≥ len` or `p` is negative, NaN or
    /// infinite; the tree is unchanged then.
    pub fn set(&mut self, i: usize, p: f64) -> Result<()> {
        if i >= self.len {
            return Err(HerdError::InvalidParameter {
                op: OP_SET,
                name: "i",
                value: i.to_string(),
                allowed: "a leaf index below len",
            });
        }
        check_priority(i, p)?;
        let mut k = self.leaves + i;
        self.sum[k] = p;
        self.min[k] = p;
        while k > 1 {
            k /= 2;
            self.sum[k] = self.sum[2 * k] + self.sum[2 * k + 1];
            self.min[k] = self.min[2 * k].min(self.min[2 * k + 1]);
        }
        Ok(())
    }

    /// The priority of leaf `i` (0 if never set), or `None` if `i ≥ len`.
    pub fn get(&self, i: usize) -> Option<f64> {
        (i < self.len).then(|| self.sum[self.leaves + i])
    }

    /// The leaves in index order (`[len]`), without copying.
    pub fn leaves(&self) -> &[f64] {
        &self.sum[self.leaves..self.leaves + self.len]
    }

    /// Σ_i p_i, read from the root in O(1).
    pub fn total(&self) -> f64 {
        self.sum[1]
    }

    /// min_i p_i over the leaves that have been set, or `None` if none has; O(1).
    pub fn min(&self) -> Option<f64> {
        let m = self.min[1];
        (m != f64::INFINITY).then_some(m)
    }

    /// The leaf i with `Σ_{j<i} p_j ≤ mass < Σ_{j≤i} p_j`, in O(log n); `None` iff the total
    /// is 0.
    ///
    /// `mass` is meant to lie in [0, total). Below 0 (or NaN) it is taken as 0; at or beyond
    /// the total, which float round-off in `u · total` can produce, the result is the last leaf
    /// with positive priority. Whatever `mass` is, a zero-priority leaf (padding included) is
    /// never returned while the total is positive: the descent enters a subtree only if its
    /// sum is positive.
    pub fn find_prefix_sum(&self, mass: f64) -> Option<usize> {
        if self.sum[1] <= 0.0 {
            return None;
        }
        // f64::max returns the other operand for NaN.
        let mut mass = mass.max(0.0);
        let mut k = 1;
        while k < self.leaves {
            let left = self.sum[2 * k];
            if mass < left {
                k *= 2;
            } else if self.sum[2 * k + 1] > 0.0 {
                mass -= left;
                k = 2 * k + 1;
            } else {
                // Only reachable when mass ≥ this subtree's sum (round-off at the right
                // edge): stay in the left child, which is positive because this node is.
                k *= 2;
            }
        }
        Some(k - self.leaves)
    }

    /// Bytes of heap memory the tree holds.
    pub fn memory_bytes(&self) -> usize {
        (self.sum.capacity() + self.min.capacity()) * size_of::<f64>()
    }
}

fn check_priority(i: usize, p: f64) -> Result<()> {
    if p.is_finite() && p >= 0.0 {
        Ok(())
    } else {
        Err(HerdError::InvalidParameter {
            op: OP_SET,
            name: "p",
            value: format!("{p} (leaf {i})"),
            allowed: "a finite priority ≥ 0",
        })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    #[test]
    fn capacity_one_is_its_own_root() {
        let mut t = SumTree::new(1).unwrap();
        assert_eq!(t.find_prefix_sum(0.0), None);
        assert_eq!(t.min(), None);
        t.set(0, 2.5).unwrap();
        assert_eq!(t.total(), 2.5);
        assert_eq!(t.min(), Some(2.5));
        assert_eq!(t.find_prefix_sum(0.0), Some(0));
        assert_eq!(t.find_prefix_sum(10.0), Some(0));
    }

    #[test]
    fn prefix_sum_boundaries_of_a_padded_tree() {
        // 5 leaves padded to 8; priorities chosen so every partial sum is exact in f64.
        let mut t = SumTree::new(5).unwrap();
        for (i, p) in [1.0, 0.0, 2.0, 0.5, 0.0].into_iter().enumerate() {
            t.set(i, p).unwrap();
        }
        assert_eq!(t.total(), 3.5);
        assert_eq!(t.min(), Some(0.0));
        let cases = [(0.0, 0), (0.999, 0), (1.0, 2), (2.999, 2), (3.0, 3), (3.499, 3)];
        for (mass, leaf) in cases {
            assert_eq!(t.find_prefix_sum(mass), Some(leaf), "mass {mass}");
        }
        // At and past the right edge: the last positive leaf, never 4 or the padding.
        for mass in [3.5, 3.5 + 1e-12, 1e300, f64::INFINITY] {
            assert_eq!(t.find_prefix_sum(mass), Some(3), "mass {mass}");
        }
        for mass in [-1.0, f64::NAN, f64::NEG_INFINITY] {
            assert_eq!(t.find_prefix_sum(mass), Some(0), "mass {mass}");
        }
    }

    #[test]
    fn invalid_set_is_an_error_and_changes_nothing() {
        let mut t = SumTree::new(3).unwrap();
        t.set(1, 4.0).unwrap();
        let before = t.clone();
        for (i, p) in [(3, 1.0), (0, -1.0), (0, f64::NAN), (0, f64::INFINITY)] {
            assert!(t.set(i, p).is_err(), "set({i}, {p})");
        }
        assert_eq!(t, before);
        assert!(SumTree::new(0).is_err());
        assert!(SumTree::new(usize::MAX).is_err());
    }

    #[test]
    fn rebuilt_tree_equals_updated_tree() {
        let ps: Vec<f64> = (0..13).map(|i| 0.1 * f64::from(i) + 1e-3).collect();
        let mut t = SumTree::new(13).unwrap();
        // Out of order, with overwrites, to exercise the "last update wins" argument.
        for &i in &[5, 0, 12, 5, 3, 7, 1, 2, 4, 6, 8, 9, 10, 11, 0] {
            t.set(i, ps[i] * 3.0).unwrap();
        }
        for (i, &p) in ps.iter().enumerate() {
            t.set(i, p).unwrap();
        }
        assert_eq!(SumTree::from_leaves(13, &ps).unwrap(), t);
        assert_eq!(t.leaves(), ps.as_slice());
    }
}
