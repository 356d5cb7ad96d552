//! The library's error type: every bad input names its field, what was wrong and what is
//! allowed, so the CLI can print it as it is and exit with status 2.

use std::path::PathBuf;

/// Everything the library can refuse or fail at.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A parameter is out of range or malformed.
    #[error("invalid {field}: {problem} (allowed: {allowed})")]
    Invalid {
        /// The option or field, as the user wrote it (e.g. `--dt`).
        field: String,
        /// What was wrong with the given value.
        problem: String,
        /// What would have been accepted.
        allowed: String,
    },
    /// A line of an input file could not be used.
    #[error("{field} file {}: {}{problem}", path.display(), line_prefix(*line))]
    FileContent {
        /// The option that named the file.
        field: String,
        /// The file.
        path: PathBuf,
        /// 1-based line number (0 when the problem concerns the whole file).
        line: usize,
        /// What was wrong.
        problem: String,
    },
    /// An input file could not be read (bad input: the user named it).
    // The OS error is part of the message and deliberately not a source, so that a chain
    // printed with `{:#}` says it once.
    #[error("{field}: cannot read {}: {err}", path.display())]
    Read {
        /// The option that named the file.
        field: String,
        /// The file.
        path: PathBuf,
        /// The underlying error (not named `source`, which would chain it a second time).
        err: std::io::Error,
    },
    /// An output file could not be written.
    #[error("{field}: cannot write {}: {err}", path.display())]
    Io {
        /// The option or output the file belongs to.
        field: String,
        /// The file.
        path: PathBuf,
        /// The underlying error (not named `source`, which would chain it a second time).
        err: std::io::Error,
    },
    /// The run was stopped (Ctrl-C, SIGTERM, SIGHUP or a progress callback) before it finished.
    #[error("interrupted before the run finished")]
    Interrupted,
    /// A figure could not be drawn.
    #[error("plot: {0}")]
    Plot(String),
    /// No GPU adapter could be used, or the GPU failed.
    #[error("GPU: {0}")]
    Gpu(String),
}

impl Error {
    /// Shorthand for [`Error::Invalid`].
    pub fn invalid(
        field: impl Into<String>,
        problem: impl Into<String>,
        allowed: impl Into<String>,
    ) -> Self {
        Error::Invalid { field: field.into(), problem: problem.into(), allowed: allowed.into() }
    }

    /// [`Error::FileContent`] for a JSON file this tool wrote that does not parse: the line
    /// and column once (serde_json's message repeats them), and whether the text is no
    /// JSON, ends early or is JSON of another shape.
    pub fn json_file(field: impl Into<String>, path: PathBuf, e: &serde_json::Error) -> Self {
        Error::FileContent { field: field.into(), path, line: e.line(), problem: json_problem(e) }
    }

    /// True when the error is the user's input (exit status 2) rather than a failure.
    pub fn is_bad_input(&self) -> bool {
        matches!(self, Error::Invalid { .. } | Error::FileContent { .. } | Error::Read { .. })
    }
}

/// `line L: ` before what is wrong on line L of a file (nothing for 0, a file with no
/// line to name), as [`Error::FileContent`] writes it.
pub fn line_prefix(line: usize) -> String {
    if line > 0 {
        format!("line {line}: ")
    } else {
        String::new()
    }
}

/// What [`Error::json_file`] says of a JSON file that does not parse, without its line:
/// the column, and whether the text is no JSON, ends early or is JSON of another shape.
pub fn json_problem(e: &serde_json::Error) -> String {
    let text = e.to_string();
    // serde_json ends a positioned message with " at line L column C".
    let msg = match text.rfind(" at line ") {
        Some(at) if e.line() > 0 => &text[..at],
        _ => &text[..],
    };
    let column = if e.line() > 0 { format!(", column {}", e.column()) } else { String::new() };
    match e.classify() {
        serde_json::error::Category::Syntax => format!("not valid JSON ({msg}{column})"),
        serde_json::error::Category::Eof => {
            format!("the file ends early, cut off or half-written ({msg})")
        }
        serde_json::error::Category::Data => {
            format!("not of the format this version writes ({msg}{column})")
        }
        serde_json::error::Category::Io => msg.to_string(),
    }
}

/// The library's result type.
pub type Result<T> = std::result::Result<T, Error>;

/// A number as an error message shows it: as Rust writes it, but in exponent form where
/// that would take more than a dozen digits (1e-300, not 0.000…1 with 300 zeros).
pub fn show_num(x: f64) -> String {
    if x == 0.0 || !x.is_finite() || (1e-4..1e12).contains(&x.abs()) {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

/// A number computed from the user's (T = steps·dt), shown as [`show_num`] does after
/// rounding to 12 significant digits, so that the last bits of rounding noise do not
/// print (0.9, not 0.8999999999999999).
pub fn show_rounded(x: f64) -> String {
    show_in_digits(x, 12)
}

/// `x` rounded to `digits` significant digits (at least 1), shown as [`show_num`] does: a
/// computed rate as `25.2`, not `25.19703…`.
pub fn show_in_digits(x: f64, digits: usize) -> String {
    if x == 0.0 || !x.is_finite() {
        return show_num(x);
    }
    show_num(format!("{x:.*e}", digits.max(1) - 1).parse().unwrap_or(x))
}

/// A time `step·dt` as the CSV files write it (`timeseries.csv`, `paths.csv`, a figure's
/// CSV): 15 significant digits, which give back the decimal the user meant (3 × 0.1 is
/// 0.3, not 0.30000000000000004) wherever it has no more digits than that, since the
/// product is off by at most two rounding errors of a double (a quarter of the last digit).
pub fn show_time(t: f64) -> String {
    // Most times are their double's shortest form already: kept without a round trip
    // (a million paths' rows in `paths.csv`).
    let plain = format!("{t}");
    let digits = plain
        .bytes()
        .skip_while(|b| matches!(b, b'0' | b'.' | b'-'))
        .filter(u8::is_ascii_digit)
        .count();
    if (1e-4..1e12).contains(&t.abs()) && digits <= 15 {
        return plain;
    }
    show_in_digits(t, 15)
}

/// `n` things in words: `1 cell`, `2 cells` (`noun` is the singular; the plural adds s).
pub fn counted(n: impl Into<u64>, noun: &str) -> String {
    let n = n.into();
    format!("{n} {noun}{}", if n == 1 { "" } else { "s" })
}

/// A size in words: bytes below 1 KiB, else KiB, MiB, GiB or TiB with three
/// significant digits at most (a small disk's 60 KiB free, not "0 MB").
pub fn show_bytes(n: u64) -> String {
    const UNITS: [&str; 5] = ["bytes", "KiB", "MiB", "GiB", "TiB"];
    let mut x = n as f64;
    let mut unit = 0;
    while x >= 1024.0 && unit < UNITS.len() - 1 {
        x /= 1024.0;
        unit += 1;
    }
    match unit {
        0 => format!("{n} bytes"),
        _ if x < 10.0 => format!("{x:.1} {}", UNITS[unit]),
        _ => format!("{x:.0} {}", UNITS[unit]),
    }
}

/// The text of an input file (`field` names the option that gave it), without the byte
/// order mark some editors put first: it is no part of the content, and would make the
/// first line's first value unreadable with nothing visible to say why.
pub fn read_text(field: &str, path: &std::path::Path) -> Result<String> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Read {
        field: field.into(),
        path: path.to_path_buf(),
        err: source,
    })?;
    Ok(match text.strip_prefix('\u{feff}') {
        Some(rest) => rest.to_string(),
        None => text,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_on_the_grid_show_the_decimal_the_user_meant() {
        // Step k of dt = m·10^-d is the decimal k·m·10^-d, written here from integers.
        let exact = |k: u64, m: u64, d: usize| {
            let digits = format!("{:0>width$}", k * m, width = d + 1);
            let (int, frac) = digits.split_at(digits.len() - d);
            let frac = frac.trim_end_matches('0');
            if frac.is_empty() {
                int.to_string()
            } else {
                format!("{int}.{frac}")
            }
        };
        assert_eq!(format!("{}", 3.0 * 0.1), "0.30000000000000004", "the case this is for");
        for (m, d) in [(1, 1), (5, 2), (5, 3), (3, 3), (7, 2), (1, 3), (25, 4), (123, 5)] {
            let dt: f64 = format!("{m}e-{d}").parse().unwrap();
            for k in (0..1_000_000u64).step_by(997).chain([1, 2, 3, 999_999, 1_000_000]) {
                // Below 1e-4 the times are written in exponent form; compare the values.
                let (got, want) = (show_time(k as f64 * dt), exact(k, m, d));
                if k as f64 * dt >= 1e-4 || k == 0 {
                    assert_eq!(got, want, "step {k} of dt = {dt}");
                } else {
                    assert_eq!(
                        got.parse::<f64>().unwrap(),
                        want.parse::<f64>().unwrap(),
                        "step {k} of dt = {dt}"
                    );
                }
            }
        }
        assert_eq!(show_time(1e-5 * 3.0), "3e-5");
    }

    #[test]
    fn sizes_show_in_the_unit_that_keeps_them_readable() {
        assert_eq!(show_bytes(0), "0 bytes");
        assert_eq!(show_bytes(1023), "1023 bytes");
        assert_eq!(show_bytes(61_440), "60 KiB");
        assert_eq!(show_bytes(1536), "1.5 KiB");
        assert_eq!(show_bytes(5 << 20), "5.0 MiB");
        assert_eq!(show_bytes(300 << 30), "300 GiB");
        assert_eq!(show_bytes(300 << 40), "300 TiB");
        assert_eq!(show_bytes(5000 << 40), "5000 TiB");
    }

    #[test]
    fn a_json_file_that_does_not_parse_says_where_once_and_what_it_is() {
        #[derive(Debug, serde::Deserialize)]
        #[allow(dead_code)]
        struct Shape {
            schema: String,
        }
        let say = |text: &str| {
            let e = serde_json::from_str::<Shape>(text).unwrap_err();
            Error::json_file("merge SHARD", PathBuf::from("s/shard.json"), &e).to_string()
        };
        assert_eq!(
            say("garbage"),
            "merge SHARD file s/shard.json: line 1: not valid JSON (expected value, column 1)"
        );
        assert_eq!(
            say("{}"),
            "merge SHARD file s/shard.json: line 1: not of the format this version writes (missing field `schema`, column 2)"
        );
        assert_eq!(
            say("{\n\"schema\": \"formation-ens"),
            "merge SHARD file s/shard.json: line 2: the file ends early, cut off or half-written (EOF while parsing a string)"
        );
        assert_eq!(
            say("{\"schema\": 5}"),
            "merge SHARD file s/shard.json: line 1: not of the format this version writes (invalid type: integer `5`, expected a string, column 12)"
        );
    }

    #[test]
    fn one_thing_is_singular_others_plural() {
        assert_eq!(counted(1u32, "cell"), "1 cell");
        assert_eq!(counted(0u32, "cell"), "0 cells");
        assert_eq!(counted(2u64, "group"), "2 groups");
    }

    #[test]
    fn computed_numbers_drop_their_rounding_noise() {
        assert_eq!(show_rounded(3.0 * 0.3), "0.9");
        assert_eq!(show_rounded(0.1 + 0.2), "0.3");
        assert_eq!(show_rounded(5000.0), "5000");
        assert_eq!(show_rounded(1.0 / 3.0), "0.333333333333");
        assert_eq!(show_rounded(27777.775), "27777.775");
        assert_eq!(show_rounded(-2e-9 / 3.0), "-6.66666666667e-10");
        assert_eq!(show_rounded(f64::INFINITY), "inf");
    }

    #[test]
    fn numbers_in_messages_stay_short() {
        assert_eq!(show_num(0.005), "0.005");
        assert_eq!(show_num(5000.0), "5000");
        assert_eq!(show_num(-2.5), "-2.5");
        assert_eq!(show_num(0.0), "0");
        assert_eq!(show_num(f64::NAN), "NaN");
        assert_eq!(show_num(1e-300), "1e-300");
        assert_eq!(show_num(-3e-9), "-3e-9");
        assert_eq!(show_num(2e14), "2e14");
    }
}
