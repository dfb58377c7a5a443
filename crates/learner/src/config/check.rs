//! [`Check`]: collects the configuration's validation errors. Each section's `check` names a key
//! once (`c.range("gamma", self.gamma, 0.0..=1.0)`) and every message is written here, in one
//! form: `SECTION.KEY = VALUE: must be ALLOWED` (`impala.gamma = 1.5: must be in [0, 1]`).
//!
//! Every comparison is false for NaN, so a NaN fails `range`, `positive` and `at_least` without a
//! special case.

use std::fmt::{self, Display};
use std::ops::{Bound, RangeBounds};

use crate::error::LearnerError;

/// The widest hidden layer a config may ask for.
pub(crate) const MAX_LAYER_WIDTH: usize = 65536;

/// The errors found so far, and the section whose keys are being checked.
#[derive(Debug, Default)]
pub(crate) struct Check {
    /// The dotted path of the section being checked (`"impala"`; empty at the top level).
    prefix: String,
    /// One message per failed check, in the order of the checks.
    errors: Vec<String>,
}

impl Check {
    /// No errors, at the top level.
    pub(crate) fn new() -> Self {
        Self::default()
    }

    /// Runs `f` with keys named relative to the section `name` (nested sections join with `.`).
    pub(crate) fn section(&mut self, name: &str, f: impl FnOnce(&mut Self)) {
        let outer = self.prefix.len();
        if !self.prefix.is_empty() {
            self.prefix.push('.');
        }
        self.prefix.push_str(name);
        f(self);
        self.prefix.truncate(outer);
    }

    /// The one place a message is written: records `key = value: must be allowed` unless `ok`.
    /// Used directly for the rules the helpers below do not express (a list, a pair of keys).
    pub(crate) fn require(&mut self, ok: bool, key: &str, value: impl Display, allowed: impl Display) {
        if ok {
            return;
        }
        let message = if self.prefix.is_empty() {
            format!("{key} = {value}: must be {allowed}")
        } else {
            format!("{}.{key} = {value}: must be {allowed}", self.prefix)
        };
        self.errors.push(message);
    }

    /// `value` lies in `range`, written in interval notation: `0.0..=1.0` is `in [0, 1]`,
    /// `0.0..1.0` is `in [0, 1)`, [`left_open`]`(0.0, 1.0)` is `in (0, 1]`.
    pub(crate) fn range<T, R>(&mut self, key: &str, value: T, range: R)
    where
        T: PartialOrd + Display,
        R: RangeBounds<T>,
    {
        let ok = range.contains(&value);
        let interval = Interval(range.start_bound(), range.end_bound());
        self.require(ok, key, value, format_args!("in {interval}"));
    }

    /// `value > 0` (`> 0`); +∞ passes.
    pub(crate) fn positive(&mut self, key: &str, value: f64) {
        self.require(value > 0.0, key, value, "> 0");
    }

    /// `value > 0` and finite; the message is that of [`Check::positive`].
    pub(crate) fn positive_finite(&mut self, key: &str, value: f64) {
        self.require(value > 0.0 && value.is_finite(), key, value, "> 0");
    }

    /// `value >= min` (`>= min`); +∞ passes.
    pub(crate) fn at_least<T: PartialOrd + Display>(&mut self, key: &str, value: T, min: T) {
        let ok = value >= min;
        self.require(ok, key, value, format_args!(">= {min}"));
    }

    /// `value >= min` and finite; the message is that of [`Check::at_least`].
    pub(crate) fn at_least_finite(&mut self, key: &str, value: f64, min: f64) {
        self.require(value >= min && value.is_finite(), key, value, format_args!(">= {min}"));
    }

    /// Every hidden-layer width is in `[1, MAX_LAYER_WIDTH]` (an empty list passes).
    pub(crate) fn layer_widths(&mut self, key: &str, widths: &[usize]) {
        self.require(
            widths_in_range(widths),
            key,
            format_args!("{widths:?}"),
            format_args!("widths in [1, {MAX_LAYER_WIDTH}]"),
        );
    }

    /// `Ok` when every check passed; otherwise one [`LearnerError::Config`] with every message,
    /// in the order they were found, joined by `; `.
    pub(crate) fn finish(self) -> Result<(), LearnerError> {
        if self.errors.is_empty() { Ok(()) } else { Err(LearnerError::Config(self.errors.join("; "))) }
    }
}

/// Whether every width is in `[1, MAX_LAYER_WIDTH]`.
pub(crate) fn widths_in_range(widths: &[usize]) -> bool {
    widths.iter().all(|w| (1..=MAX_LAYER_WIDTH).contains(w))
}

/// The interval `(lo, hi]`, which Rust's range syntax cannot write.
pub(crate) fn left_open<T>(lo: T, hi: T) -> (Bound<T>, Bound<T>) {
    (Bound::Excluded(lo), Bound::Included(hi))
}

/// A range in interval notation: `[0, 1]`, `[0, 1)`, `(0, 1]`; an unbounded end is `-inf`/`inf`.
struct Interval<'a, T>(Bound<&'a T>, Bound<&'a T>);

impl<T: Display> Display for Interval<'_, T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.0 {
            Bound::Included(lo) => write!(f, "[{lo}, ")?,
            Bound::Excluded(lo) => write!(f, "({lo}, ")?,
            Bound::Unbounded => write!(f, "(-inf, ")?,
        }
        match self.1 {
            Bound::Included(hi) => write!(f, "{hi}]"),
            Bound::Excluded(hi) => write!(f, "{hi})"),
            Bound::Unbounded => write!(f, "inf)"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The messages of a `Check` run on `f` inside the section `impala`.
    fn messages(f: impl FnOnce(&mut Check)) -> Vec<String> {
        let mut c = Check::new();
        c.section("impala", f);
        c.errors
    }

    #[test]
    fn the_message_names_section_key_value_and_allowed_range() {
        assert_eq!(messages(|c| c.range("gamma", 1.5, 0.0..=1.0)), ["impala.gamma = 1.5: must be in [0, 1]"]);
        let mut c = Check::new();
        c.at_least("total_env_steps", 0u64, 1);
        assert_eq!(c.errors, ["total_env_steps = 0: must be >= 1"], "no prefix at the top level");
        let e = c.finish().unwrap_err();
        assert!(matches!(&e, LearnerError::Config(m) if m == "total_env_steps = 0: must be >= 1"), "{e}");
    }

    #[test]
    fn inclusive_bounds_accept_both_ends() {
        assert!(
            messages(|c| {
                c.range("gamma", 0.0, 0.0..=1.0);
                c.range("gamma", 1.0, 0.0..=1.0);
                c.range("count", 1u32, 1..=1024);
                c.range("count", 1024u32, 1..=1024);
            })
            .is_empty()
        );
        assert_eq!(
            messages(|c| {
                c.range("gamma", -1e-12, 0.0..=1.0);
                c.range("count", 1025u32, 1..=1024);
            }),
            [
                "impala.gamma = -0.000000000001: must be in [0, 1]",
                "impala.count = 1025: must be in [1, 1024]"
            ]
        );
    }

    #[test]
    fn exclusive_bounds_reject_their_end() {
        assert_eq!(
            messages(|c| {
                c.range("rmsprop_alpha", 0.0, 0.0..1.0);
                c.range("rmsprop_alpha", 1.0, 0.0..1.0);
                c.range("lr", 1.0, left_open(0.0, 1.0));
                c.range("lr", 0.0, left_open(0.0, 1.0));
            }),
            ["impala.rmsprop_alpha = 1: must be in [0, 1)", "impala.lr = 0: must be in (0, 1]"]
        );
        assert_eq!(messages(|c| c.positive("eps", 0.0)), ["impala.eps = 0: must be > 0"]);
        assert!(messages(|c| c.positive("eps", 1e-300)).is_empty());
    }

    #[test]
    fn nan_is_rejected_by_every_check() {
        let nan = f64::NAN;
        assert_eq!(
            messages(|c| {
                c.range("a", nan, 0.0..=1.0);
                c.range("b", nan, 0.0..1.0);
                c.range("c", nan, left_open(0.0, 1.0));
                c.positive("d", nan);
                c.positive_finite("e", nan);
                c.at_least("f", nan, 0.0);
                c.at_least_finite("g", nan, 0.0);
            }),
            [
                "impala.a = NaN: must be in [0, 1]",
                "impala.b = NaN: must be in [0, 1)",
                "impala.c = NaN: must be in (0, 1]",
                "impala.d = NaN: must be > 0",
                "impala.e = NaN: must be > 0",
                "impala.f = NaN: must be >= 0",
                "impala.g = NaN: must be >= 0",
            ]
        );
    }

    #[test]
    fn infinity_passes_the_plain_bounds_and_fails_the_finite_ones() {
        let inf = f64::INFINITY;
        assert_eq!(
            messages(|c| {
                c.positive("a", inf);
                c.at_least("b", inf, 0.0);
                c.positive_finite("c", inf);
                c.at_least_finite("d", inf, 0.0);
                c.range("e", inf, 0.0..=1024.0);
            }),
            [
                "impala.c = inf: must be > 0",
                "impala.d = inf: must be >= 0",
                "impala.e = inf: must be in [0, 1024]"
            ]
        );
    }

    #[test]
    fn layer_widths_are_listed_with_the_allowed_range() {
        assert!(messages(|c| c.layer_widths("hidden", &[1, MAX_LAYER_WIDTH])).is_empty());
        assert!(messages(|c| c.layer_widths("hidden", &[])).is_empty(), "emptiness is the caller's rule");
        assert_eq!(
            messages(|c| c.layer_widths("hidden", &[64, 0])),
            ["impala.hidden = [64, 0]: must be widths in [1, 65536]"]
        );
        assert!(!widths_in_range(&[MAX_LAYER_WIDTH + 1]));
    }

    #[test]
    fn sections_nest_and_restore_the_prefix_and_errors_keep_their_order() {
        let mut c = Check::new();
        c.range("x", 2, 0..=1);
        c.section("a", |c| {
            c.range("x", 2, 0..=1);
            c.section("b", |c| c.range("x", 2, 0..=1));
            c.range("y", 2, 0..=1);
        });
        c.range("z", 2, 0..=1);
        let e = c.finish().unwrap_err().to_string();
        assert_eq!(
            e,
            "invalid configuration: x = 2: must be in [0, 1]; a.x = 2: must be in [0, 1]; \
             a.b.x = 2: must be in [0, 1]; a.y = 2: must be in [0, 1]; z = 2: must be in [0, 1]"
        );
        assert!(Check::new().finish().is_ok());
    }
}
