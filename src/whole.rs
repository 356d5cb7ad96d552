//! Whole numbers (counts and seeds) as a user writes them: digits, or a whole number in
//! decimal or exponent form up to 2^53 (`1e6`), on the command line and in scenario
//! files alike, with an error that says what was wrong and what is allowed.

/// Every integer up to 2^53 is exact in f64, so a whole number in exponent form up to it
/// stands for exactly one integer.
const EXACT: u64 = 1 << 53;

/// An unsigned integer type a count or seed is read into.
pub trait WholeNumber: TryFrom<u64> + Copy + Send + Sync + 'static {
    /// The largest value, as u64.
    const MAX: u64;
}
impl WholeNumber for u32 {
    const MAX: u64 = u32::MAX as u64;
}
impl WholeNumber for u64 {
    const MAX: u64 = u64::MAX;
}
impl WholeNumber for usize {
    const MAX: u64 = usize::MAX as u64;
}

/// The whole numbers a count or seed may take: `lo ..= hi`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Bounds {
    /// The smallest.
    pub lo: u64,
    /// The largest.
    pub hi: u64,
}

impl Bounds {
    /// Every value of `T`.
    pub const fn of<T: WholeNumber>() -> Self {
        Bounds { lo: 0, hi: T::MAX }
    }

    /// The values in words.
    fn range(self) -> String {
        let exponent = if self.hi > EXACT { ", or e.g. 1e6 up to 2^53" } else { " or e.g. 1e6" };
        format!("a whole number {} ..= {}, in digits{exponent}", self.lo, self.hi)
    }

    /// What the bounds allow (the end of every error).
    fn allowed(self) -> String {
        format!("(allowed: {})", self.range())
    }

    /// `v`, or "too large"/"too small".
    fn fit(self, v: u64) -> Result<u64, String> {
        match v {
            v if v > self.hi => Err(format!("too large {}", self.allowed())),
            v if v < self.lo => Err(format!("too small {}", self.allowed())),
            v => Ok(v),
        }
    }

    /// A number read as a float (`1e6`, `2.5e3`): finite, not negative, whole, at most
    /// 2^53 (beyond it exponent form could stand for a rounded integer), within bounds.
    fn of_float(self, x: f64) -> Result<u64, String> {
        match x {
            x if !x.is_finite() => Err(format!("not a finite number {}", self.allowed())),
            x if x < 0.0 => Err(format!("negative {}", self.allowed())),
            x if x.fract() != 0.0 => Err(format!("not a whole number {}", self.allowed())),
            x if x <= EXACT as f64 => self.fit(x as u64),
            _ => Err(format!("too large for exponent form {}", self.allowed())),
        }
    }

    /// A count or seed from text: digits (exact up to `u64`'s maximum), or a whole number
    /// in decimal or exponent form up to 2^53 (`1e6`, `2.5e3`), within bounds.
    pub fn parse(self, s: &str) -> Result<u64, String> {
        let t = s.trim();
        if let Ok(v) = t.parse::<u64>() {
            return self.fit(v);
        }
        match t.parse::<f64>() {
            // Digits past u64's range parse as a float.
            Ok(x) if x.is_finite() && x > EXACT as f64 && t.bytes().all(|b| b.is_ascii_digit()) => {
                Err(format!("too large {}", self.allowed()))
            }
            Ok(x) => self.of_float(x),
            Err(_) => Err(format!("not a number {}", self.allowed())),
        }
    }
}

/// A path count: 1 ..= 2^32 − 1 (the Philox path counter is 32 bits).
pub const PATHS: Bounds = Bounds { lo: 1, hi: u32::MAX as u64 };

/// `v` as `T` (within `T`'s bounds).
fn to<T: WholeNumber>(v: u64) -> T {
    T::try_from(v).ok().expect("a value within T's bounds")
}

/// A count or seed from text: digits (exact up to `T`'s maximum), or a whole number in
/// decimal or exponent form up to 2^53 (`1e6`, `2.5e3`), within `T`'s range.
pub fn parse<T: WholeNumber>(s: &str) -> Result<T, String> {
    Bounds::of::<T>().parse(s).map(to)
}

/// A path count from text ([`PATHS`]), as [`parse`] reads it.
pub fn parse_paths(s: &str) -> Result<u64, String> {
    PATHS.parse(s)
}

/// Reads a count or seed from a scenario file or JSON: an integer, or a float that is a
/// whole number (`paths = 1e6` in TOML), with [`parse`]'s rules for a float
/// (`#[serde(deserialize_with = "crate::whole::deserialize")]`).
pub fn deserialize<'de, D: serde::Deserializer<'de>, T: WholeNumber>(d: D) -> Result<T, D::Error> {
    d.deserialize_any(Visitor(Bounds::of::<T>())).map(to)
}

/// [`deserialize`] for a path count ([`PATHS`]).
pub fn deserialize_paths<'de, D: serde::Deserializer<'de>>(d: D) -> Result<u64, D::Error> {
    d.deserialize_any(Visitor(PATHS))
}

/// [`deserialize`] for an optional count or seed (absent or `null`: none).
pub fn deserialize_option<'de, D: serde::Deserializer<'de>, T: WholeNumber>(
    d: D,
) -> Result<Option<T>, D::Error> {
    struct Opt<T>(std::marker::PhantomData<T>);
    impl<'de, T: WholeNumber> serde::de::Visitor<'de> for Opt<T> {
        type Value = Option<T>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("a whole number or nothing")
        }
        fn visit_none<E: serde::de::Error>(self) -> Result<Self::Value, E> {
            Ok(None)
        }
        fn visit_unit<E: serde::de::Error>(self) -> Result<Self::Value, E> {
            Ok(None)
        }
        fn visit_some<D: serde::Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
            deserialize(d).map(Some)
        }
    }
    d.deserialize_option(Opt(std::marker::PhantomData))
}

/// Reads a whole number within its bounds.
struct Visitor(Bounds);

impl<'de> serde::de::Visitor<'de> for Visitor {
    type Value = u64;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str(&self.0.range())
    }
    fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<u64, E> {
        self.0.fit(v).map_err(E::custom)
    }
    fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<u64, E> {
        match u64::try_from(v) {
            Ok(v) => self.0.fit(v).map_err(E::custom),
            Err(_) => Err(E::custom(format!("negative {}", self.0.allowed()))),
        }
    }
    fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<u64, E> {
        self.0.of_float(v).map_err(E::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn whole_numbers_in_digits_or_exact_exponent_form() {
        assert_eq!(parse::<u64>("10000"), Ok(10_000));
        assert_eq!(parse::<u64>("1e6"), Ok(1_000_000));
        assert_eq!(parse::<u32>("2.5e3"), Ok(2500));
        assert_eq!(parse::<u64>("18446744073709551615"), Ok(u64::MAX));
        assert_eq!(parse::<u64>("9007199254740992"), Ok(1 << 53));
        assert_eq!(parse::<u64>("9.007199254740992e15"), Ok(1 << 53));
        assert_eq!(parse::<u32>("4294967295"), Ok(u32::MAX));
        for (text, problem) in [
            ("1.5", "not a whole number"),
            ("-1", "negative"),
            ("-1e3", "negative"),
            ("x", "not a number"),
            ("", "not a number"),
            ("inf", "not a finite number"),
            ("NaN", "not a finite number"),
            ("4294967296", "too large"),
            ("1e10", "too large"),
        ] {
            let e = parse::<u32>(text).unwrap_err();
            assert!(e.starts_with(problem), "{text}: {e}");
            assert!(
                e.contains("(allowed: a whole number 0 ..= 4294967295, in digits or e.g. 1e6)"),
                "{text}: {e}"
            );
        }
        // Past 2^53 exponent form could stand for a rounded integer; digits are exact.
        assert!(parse::<u64>("1e16").unwrap_err().starts_with("too large for exponent form"));
        assert_eq!(
            parse::<u64>("18446744073709551616").unwrap_err(),
            "too large (allowed: a whole number 0 ..= 18446744073709551615, in digits, or e.g. 1e6 up to 2^53)"
        );
    }

    #[test]
    fn a_path_count_says_its_own_range() {
        assert_eq!(parse_paths("1e6"), Ok(1_000_000));
        assert_eq!(parse_paths("4294967295"), Ok(u32::MAX as u64));
        for (text, problem) in [
            ("1.5", "not a whole number"),
            ("0", "too small"),
            ("4294967296", "too large"),
            ("-2", "negative"),
        ] {
            let e = parse_paths(text).unwrap_err();
            assert!(e.starts_with(problem), "{text}: {e}");
            assert!(
                e.ends_with("(allowed: a whole number 1 ..= 4294967295, in digits or e.g. 1e6)"),
                "{text}: {e}"
            );
        }
        #[derive(serde::Deserialize)]
        struct P {
            #[serde(deserialize_with = "deserialize_paths")]
            paths: u64,
        }
        let read =
            |t: &str| toml::from_str::<P>(t).map(|p| p.paths).map_err(|e| e.message().to_string());
        assert_eq!(read("paths = 1e4"), Ok(10_000));
        let e = read("paths = 2.5").unwrap_err();
        assert!(
            e.starts_with("not a whole number (allowed: a whole number 1 ..= 4294967295"),
            "{e}"
        );
        assert!(read("paths = 0").unwrap_err().starts_with("too small"));
    }

    #[derive(serde::Deserialize, Debug)]
    struct Counts {
        #[serde(deserialize_with = "deserialize")]
        n: u32,
        #[serde(default, deserialize_with = "deserialize_option")]
        m: Option<u64>,
    }

    #[test]
    fn files_take_the_same_whole_numbers_as_the_command_line() {
        let read = |t: &str| {
            toml::from_str::<Counts>(t).map(|c| (c.n, c.m)).map_err(|e| e.message().to_string())
        };
        assert_eq!(read("n = 1e6"), Ok((1_000_000, None)));
        assert_eq!(read("n = 7\nm = 2.5e3"), Ok((7, Some(2500))));
        assert_eq!(read("n = 1_000"), Ok((1000, None)));
        for (text, problem) in [
            ("n = 1.5", "not a whole number"),
            ("n = -3", "negative"),
            ("n = 5e9", "too large"),
            ("n = 1\nm = -1.0", "negative"),
        ] {
            let e = read(text).unwrap_err();
            assert!(
                e.starts_with(problem) && e.contains("(allowed: a whole number"),
                "{text}: {e}"
            );
        }
        assert!(read("n = \"10\"").unwrap_err().contains("expected a whole number"));
        let json: Counts = serde_json::from_str(r#"{"n": 12, "m": null}"#).unwrap();
        assert_eq!((json.n, json.m), (12, None));
        let json: Counts = serde_json::from_str(r#"{"n": 12, "m": 18446744073709551615}"#).unwrap();
        assert_eq!(json.m, Some(u64::MAX));
    }
}
