//! The one way a setting's allowed range is written: once, as a [`Range`] that both tests a
//! value and names itself in the error every config reader gives (`KEY must be in RANGE,
//! got VALUE`; the config crate, the dual controller and the coordinator), and every
//! command line's flag check ([`Range::require`]: the actor, the launcher, the learner
//! service, the transport's settings).

use std::fmt;

/// An allowed range. A float must also be finite: NaN and ±inf are outside every range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Range<T> {
    /// `lo..=hi`, integers as the command lines write them.
    Ints(T, T),
    /// `>= lo`.
    AtLeast(T),
    /// `[lo, hi]`.
    Closed(T, T),
    /// `[lo, hi)`.
    ClosedOpen(T, T),
    /// `(lo, hi]`.
    OpenClosed(T, T),
    /// `(lo, hi)`.
    Open(T, T),
    /// `[lo, inf)`.
    From(T),
    /// `(lo, inf)`.
    Above(T),
}

/// What a range can hold: ordered, printable, and finite or not.
pub trait Bounded: PartialOrd + Copy + fmt::Display {
    fn is_finite_value(self) -> bool {
        true
    }
}

impl Bounded for f64 {
    fn is_finite_value(self) -> bool {
        self.is_finite()
    }
}

macro_rules! bounded_ints {
    ($($t:ty),*) => { $( impl Bounded for $t {} )* };
}
bounded_ints!(u8, u16, u32, u64, usize, i32, i64);

impl<T: Bounded> Range<T> {
    /// Whether `v` is inside.
    pub fn contains(&self, v: T) -> bool {
        use Range::*;
        v.is_finite_value()
            && match *self {
                Ints(lo, hi) | Closed(lo, hi) => lo <= v && v <= hi,
                ClosedOpen(lo, hi) => lo <= v && v < hi,
                OpenClosed(lo, hi) => lo < v && v <= hi,
                Open(lo, hi) => lo < v && v < hi,
                AtLeast(lo) | From(lo) => lo <= v,
                Above(lo) => lo < v,
            }
    }

    /// `Ok` if `v` is inside, else the `(range, value)` texts of the error.
    pub fn check(&self, v: T) -> Result<(), (String, String)> {
        if self.contains(v) {
            Ok(())
        } else {
            Err((self.to_string(), v.to_string()))
        }
    }
}

impl<T: Bounded> Range<T> {
    /// `Ok` if `v` is inside, else the error naming `name` (a flag or a key), the range and
    /// `v`: `--envs must be in 1..=64, got 0`, `--episodes must be at least 1, got 0`.
    pub fn require(self, name: &str, v: T) -> Result<(), OutOfRange> {
        if self.contains(v) {
            return Ok(());
        }
        let range = match self {
            Range::AtLeast(lo) => format!("at least {lo}"),
            other => format!("in {other}"),
        };
        Err(OutOfRange {
            name: name.to_string(),
            range,
            value: v.to_string(),
        })
    }
}

/// A value outside its [`Range`], from [`Range::require`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{name} must be {range}, got {value}")]
pub struct OutOfRange {
    pub name: String,
    /// `in 1..=64`, `at least 1`.
    pub range: String,
    pub value: String,
}

impl<T: fmt::Display> fmt::Display for Range<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use Range::*;
        match self {
            Ints(lo, hi) => write!(f, "{lo}..={hi}"),
            AtLeast(lo) => write!(f, ">= {lo}"),
            Closed(lo, hi) => write!(f, "[{lo}, {hi}]"),
            ClosedOpen(lo, hi) => write!(f, "[{lo}, {hi})"),
            OpenClosed(lo, hi) => write!(f, "({lo}, {hi}]"),
            Open(lo, hi) => write!(f, "({lo}, {hi})"),
            From(lo) => write!(f, "[{lo}, inf)"),
            Above(lo) => write!(f, "({lo}, inf)"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Range::*;

    #[test]
    fn each_range_tests_what_it_prints() {
        assert!(Closed(0.0, 1.0).contains(1.0) && !Closed(0.0, 1.0).contains(1.5));
        assert!(ClosedOpen(0.0, 1.0).contains(0.0) && !ClosedOpen(0.0, 1.0).contains(1.0));
        assert!(OpenClosed(0.0, 1.0).contains(1.0) && !OpenClosed(0.0, 1.0).contains(0.0));
        assert!(!Open(0.0, 1.0).contains(0.0) && !Open(0.0, 1.0).contains(1.0));
        assert!(From(0.0).contains(0.0) && !From(0.0).contains(f64::INFINITY));
        assert!(!Above(0.0).contains(0.0) && !Above(0.0).contains(f64::NAN));
        assert!(Ints(1u32, 64).contains(64) && !Ints(1u32, 64).contains(0));
        assert!(AtLeast(1u64).contains(1) && !AtLeast(1u64).contains(0));
        assert_eq!(OpenClosed(0.0, 1.0).to_string(), "(0, 1]");
        assert_eq!(From(0.0).to_string(), "[0, inf)");
        assert_eq!(Ints(1usize, 1024).to_string(), "1..=1024");
        assert_eq!(AtLeast(1u64).to_string(), ">= 1");
        assert_eq!(
            Closed(1usize, 1_000_000).check(0),
            Err(("[1, 1000000]".into(), "0".into()))
        );
    }

    #[test]
    fn require_names_the_flag_the_range_and_the_value() {
        assert_eq!(Ints(1usize, 64).require("--envs", 64), Ok(()));
        let e = Ints(1usize, 64).require("--envs", 0).unwrap_err();
        assert_eq!(e.to_string(), "--envs must be in 1..=64, got 0");
        let e = AtLeast(1u64).require("--episodes", 0).unwrap_err();
        assert_eq!(e.to_string(), "--episodes must be at least 1, got 0");
        let e = Above(0.0).require("--x", f64::NAN).unwrap_err();
        assert_eq!(e.to_string(), "--x must be in (0, inf), got NaN");
    }
}
