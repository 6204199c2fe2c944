//! The one way a setting's allowed range is written: once, as a [`Range`] that both tests a
//! value and names itself in the error every config reader gives (`KEY must be in RANGE,
//! got VALUE`; the config crate, the dual controller and the coordinator).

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
}
