//! The grid of a sweep: the parameters it can vary, their lists and ranges
//! (`a,b,c`, `lo..hi:N`, `lo..hi:lin:N`, `lo..hi:log:N`), and the cells' scenarios.

use crate::error::{show_num, Error, Result};
use crate::model::{GraphSpec, InitSpec, Schedule, Scheme};
use crate::scenario::{Resolved, Scenario};

/// A parameter a sweep can vary.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Param {
    /// The graph.
    Graph,
    /// The number of agents.
    Agents,
    /// The dimension.
    Dim,
    /// The schedule.
    Schedule,
    /// Noise level c1.
    C1,
    /// Cooling rate c2.
    C2,
    /// The initial-condition spread (σ of `gaussian`, half-width of `box`).
    InitSpread,
    /// The step.
    Dt,
    /// The time-stepping scheme.
    Scheme,
    /// The horizon.
    TEnd,
}

impl Param {
    /// The option name.
    pub fn name(self) -> &'static str {
        match self {
            Param::Graph => "graph",
            Param::Agents => "agents",
            Param::Dim => "dim",
            Param::Schedule => "schedule",
            Param::C1 => "c1",
            Param::C2 => "c2",
            Param::InitSpread => "init-spread",
            Param::Dt => "dt",
            Param::Scheme => "scheme",
            Param::TEnd => "t-end",
        }
    }

    /// The parameter of an option name.
    pub fn from_name(name: &str) -> Option<Param> {
        [
            Param::Graph,
            Param::Agents,
            Param::Dim,
            Param::Schedule,
            Param::C1,
            Param::C2,
            Param::InitSpread,
            Param::Dt,
            Param::Scheme,
            Param::TEnd,
        ]
        .into_iter()
        .find(|p| p.name() == name)
    }

    /// True for a parameter whose values are numbers (false for graphs, schedules and
    /// schemes).
    pub fn numeric(self) -> bool {
        !matches!(self, Param::Graph | Param::Schedule | Param::Scheme)
    }
}

/// One value of a swept parameter.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    /// A number.
    Num(f64),
    /// A word (graph, schedule or scheme).
    Word(String),
}

impl std::fmt::Display for Value {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Value::Num(x) => write!(f, "{x}"),
            Value::Word(w) => f.write_str(w),
        }
    }
}

/// The most values one range (`lo..hi:N`) makes.
const MAX_RANGE_VALUES: usize = 10_000;

/// Parses a list (`a,b,c`) or a range (`lo..hi:N`, `lo..hi:lin:N`, `lo..hi:log:N`).
pub fn parse_values(param: Param, text: &str) -> Result<Vec<Value>> {
    let field = format!("--{}", param.name());
    let allowed = if param.numeric() {
        format!("a comma-separated list (0.1,0.5) or a range lo..hi:N, lo..hi:lin:N or lo..hi:log:N (N from 2 to {MAX_RANGE_VALUES}; log needs lo > 0)")
    } else {
        "a comma-separated list".to_string()
    };
    let bad = |problem: String| Error::invalid(field.clone(), problem, allowed.as_str());
    if text.trim().is_empty() {
        return Err(bad("an empty list".into()));
    }
    if let Some((lo, rest)) = text.split_once("..") {
        if !param.numeric() {
            return Err(bad(format!("'{text}' is a range")));
        }
        let parts: Vec<&str> = rest.split(':').collect();
        let (hi, kind, n) = match parts.as_slice() {
            [hi, n] => (*hi, "lin", *n),
            [hi, kind, n] => (*hi, *kind, *n),
            _ => return Err(bad(format!("'{text}' is not lo..hi:N or lo..hi:lin|log:N"))),
        };
        let num = |s: &str| {
            s.trim()
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| bad(format!("'{s}' is not a number")))
        };
        let (lo, hi) = (num(lo)?, num(hi)?);
        // A count as every other count is read (digits or exponent form: 1e3).
        let n: usize = crate::whole::parse::<usize>(n)
            .ok()
            .filter(|&n| n >= 2)
            .ok_or_else(|| bad(format!("'{}' is not a count ≥ 2", n.trim())))?;
        if n > MAX_RANGE_VALUES {
            return Err(bad(format!("{n} values in one range, more than {MAX_RANGE_VALUES}")));
        }
        let values = match kind {
            "lin" => (0..n)
                .map(|k| round_sig(lo + (hi - lo) * k as f64 / (n - 1) as f64))
                .collect::<Vec<_>>(),
            "log" => {
                if lo <= 0.0 || hi <= 0.0 {
                    return Err(bad(format!("a log range needs lo, hi > 0, not {lo}..{hi}")));
                }
                (0..n)
                    .map(|k| {
                        10f64.powf(
                            lo.log10() + (hi.log10() - lo.log10()) * k as f64 / (n - 1) as f64,
                        )
                    })
                    .map(round_sig)
                    .collect()
            }
            other => return Err(bad(format!("'{other}' is neither lin nor log"))),
        };
        return no_repeats(values.into_iter().map(Value::Num).collect(), bad);
    }
    let values = text
        .split(',')
        .map(|t| {
            let t = t.trim();
            if param.numeric() {
                t.parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .map(Value::Num)
                    .ok_or_else(|| bad(format!("'{t}' is not a number")))
            } else if t.is_empty() {
                Err(bad("an empty item".into()))
            } else {
                Ok(Value::Word(t.to_string()))
            }
        })
        .collect::<Result<Vec<_>>>()?;
    no_repeats(values, bad)
}

/// Refuses a value given twice: its cells would be the same scenario run twice, with the
/// same paths (every cell draws from the same seed).
fn no_repeats(values: Vec<Value>, bad: impl Fn(String) -> Error) -> Result<Vec<Value>> {
    for (k, v) in values.iter().enumerate() {
        if let Some(j) = values[..k].iter().position(|w| w == v) {
            return Err(bad(format!(
                "{v} is given twice (values {} and {} of {}), which would run the same cell twice",
                j + 1,
                k + 1,
                values.len()
            )));
        }
    }
    Ok(values)
}

/// Twelve significant digits, so that log-spaced values print as 0.001, not 0.0009999999.
fn round_sig(x: f64) -> f64 {
    format!("{x:.11e}").parse().unwrap_or(x)
}

/// The grid: parameters in a fixed order, each with its values.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Grid {
    /// (parameter, values), in [`Param`] order.
    pub axes: Vec<(Param, Vec<Value>)>,
    /// T = horizon_c2 / c2 in every cell, to the nearest whole step, when set (noise
    /// down to c1·e^−K at T).
    pub horizon_c2: Option<f64>,
}

impl Grid {
    /// Adds an axis (replacing an earlier one of the same parameter).
    pub fn set(&mut self, p: Param, values: Vec<Value>) {
        self.axes.retain(|(q, _)| *q != p);
        self.axes.push((p, values));
        self.axes.sort_by_key(|(q, _)| *q);
    }

    /// Number of cells.
    pub fn len(&self) -> usize {
        self.axes.iter().map(|(_, v)| v.len()).product()
    }

    /// True when there is no cell (never: an empty grid has one cell, the base).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The values of cell `k` (the last axis varies fastest).
    pub fn cell(&self, mut k: usize) -> Vec<(Param, Value)> {
        let mut out = vec![];
        for (p, vals) in self.axes.iter().rev() {
            out.push((*p, vals[k % vals.len()].clone()));
            k /= vals.len();
        }
        out.reverse();
        out
    }

    /// The scenario of cell `k` on `base`.
    pub fn scenario(&self, base: &Scenario, k: usize) -> Result<Scenario> {
        let mut s = base.clone();
        for (p, v) in self.cell(k) {
            let num = match &v {
                Value::Num(x) => *x,
                Value::Word(_) => f64::NAN,
            };
            let word = v.to_string();
            match p {
                Param::Graph => s.graph = word.parse::<GraphSpec>()?,
                Param::Schedule => s.schedule = word.parse::<Schedule>()?,
                Param::Scheme => s.scheme = word.parse::<Scheme>()?,
                Param::Agents => s.agents = Some(integer("--agents", num)?),
                Param::Dim => s.dim = Some(integer("--dim", num)?),
                Param::C1 => s.c1 = num,
                Param::C2 => s.c2 = num,
                Param::Dt => s.dt = num,
                Param::TEnd => s.t_end = num,
                Param::InitSpread => {
                    s.init = match s.init {
                        InitSpec::Gaussian { .. } => InitSpec::Gaussian { sigma: num },
                        InitSpec::Box { .. } => InitSpec::Box { half: num },
                        _ => {
                            return Err(Error::invalid(
                                "--init-spread",
                                "the initial condition is not random",
                                "--init gaussian or --init box in the base scenario",
                            ))
                        }
                    }
                }
            }
        }
        if let Some(k) = self.horizon_c2 {
            if !(k.is_finite() && k > 0.0) {
                return Err(Error::invalid(
                    "--horizon-c2",
                    show_num(k),
                    "a finite number K > 0 (T = K/c2), e.g. 5",
                ));
            }
            if s.c2.is_nan() || s.c2 <= 0.0 {
                return Err(Error::invalid(
                    "--horizon-c2",
                    format!("c2 = {} in a cell", show_num(s.c2)),
                    "c2 > 0 in every cell",
                ));
            }
            s.t_end = k / s.c2;
        }
        Ok(s)
    }
}

fn integer(field: &str, x: f64) -> Result<usize> {
    if x.fract() == 0.0 && (1.0..1e9).contains(&x) {
        Ok(x as usize)
    } else {
        Err(Error::invalid(field, format!("{x}"), "a positive integer"))
    }
}

impl Grid {
    /// Every cell's scenario on `base`, resolved: a bad cell is refused before anything
    /// runs.
    pub fn resolve_cells(&self, base: &Scenario) -> Result<Vec<Resolved>> {
        (0..self.len()).map(|k| self.scenario(base, k)?.resolve()).collect()
    }

    /// One notice for the cells whose dt is too long for their target formation to hold
    /// ([`Resolved::step_note`]), naming the first three; None when there are none.
    pub fn step_note(&self, cells: &[Resolved]) -> Option<String> {
        let unstable: Vec<String> = cells
            .iter()
            .enumerate()
            .filter_map(|(k, cell)| {
                let u = cell.unstable_step()?;
                Some(format!(
                    "cell {k} (dt = {}, 2/λ_max = {})",
                    show_num(u.dt),
                    crate::error::show_in_digits(u.stable_below, 3)
                ))
            })
            .collect();
        if unstable.is_empty() {
            return None;
        }
        let more = if unstable.len() > 3 {
            format!(", and {} more", unstable.len() - 3)
        } else {
            String::new()
        };
        Some(format!(
            "note: in {} of {} cells dt is too long for the target formation to hold (dt·λ_max ≥ 2 for the drift linearized at the targets), so no path of theirs can settle there: {}{more}",
            unstable.len(),
            cells.len(),
            unstable[..unstable.len().min(3)].join("; ")
        ))
    }

    /// One notice for the cells whose `--t-end` is not a whole number of steps of their dt
    /// (each ends at the nearest whole step, so the horizons differ from the one asked
    /// for), naming the first three; None when there are none, or with `--horizon-c2`,
    /// whose T = K/c2 is rounded to a whole step by design. `cells` are
    /// [`Grid::resolve_cells`]'s.
    pub fn horizon_note(&self, base: &Scenario, cells: &[Resolved]) -> Result<Option<String>> {
        if self.horizon_c2.is_some() {
            return Ok(None);
        }
        let mut moved = Vec::new();
        for (k, cell) in cells.iter().enumerate() {
            let asked = self.scenario(base, k)?.t_end;
            if cell.horizon_note(asked).is_some() {
                moved.push(format!(
                    "cell {k} (dt = {}) ends at T = {} for {}",
                    show_num(cell.grid.dt),
                    crate::error::show_rounded(cell.grid.t_end()),
                    show_num(asked)
                ));
            }
        }
        if moved.is_empty() {
            return Ok(None);
        }
        let more =
            if moved.len() > 3 { format!(", and {} more", moved.len() - 3) } else { String::new() };
        Ok(Some(format!(
            "note: in {} of {} cells T is not a whole number of steps of dt, so the cell ends at the nearest whole step: {}{more} (sweep.csv's t_end is each cell's horizon)",
            moved.len(),
            cells.len(),
            moved[..moved.len().min(3)].join("; ")
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_and_ranges_parse() {
        assert_eq!(
            parse_values(Param::C1, "0.1,0.5").unwrap(),
            vec![Value::Num(0.1), Value::Num(0.5)]
        );
        let v = parse_values(Param::C2, "1e-4..1e-1:log:4").unwrap();
        assert_eq!(v, vec![Value::Num(1e-4), Value::Num(1e-3), Value::Num(1e-2), Value::Num(1e-1)]);
        assert_eq!(
            parse_values(Param::Dt, "0.1..0.3:3").unwrap(),
            vec![Value::Num(0.1), Value::Num(0.2), Value::Num(0.3)]
        );
        // The count in exponent form, as every count: 1e1 is 10 values.
        assert_eq!(
            parse_values(Param::C1, "0.1..1:lin:1e1").unwrap(),
            parse_values(Param::C1, "0.1..1:lin:10").unwrap()
        );
        assert_eq!(parse_values(Param::C1, "0.1..1:1e4").unwrap().len(), MAX_RANGE_VALUES);
        assert_eq!(
            parse_values(Param::Graph, "star,circle").unwrap(),
            vec![Value::Word("star".into()), Value::Word("circle".into())]
        );
    }

    #[test]
    fn bad_ranges_are_refused_with_the_option_named() {
        for (p, text) in [
            (Param::C2, "1e-4..1e-1:log:1"),
            (Param::C2, "0..1:log:3"),
            (Param::C2, "1..2:cubic:3"),
            (Param::C1, "a,b"),
            (Param::C1, ""),
            (Param::Graph, "star..circle:2"),
            (Param::Dt, "0.1..:3"),
            (Param::Dt, "1..2:3:4:5"),
            (Param::Dt, "0.05,0.05"),
            (Param::Graph, "star, star"),
            (Param::C1, "0.1..0.1:3"),
        ] {
            let e = parse_values(p, text).unwrap_err().to_string();
            assert!(e.contains(&format!("--{}", p.name())), "{text}: {e}");
        }
        // Too many values say the limit; a count that is no whole number says so.
        let e = parse_values(Param::C1, "0.1..0.5:1e9").unwrap_err().to_string();
        assert!(
            e.contains("1000000000 values in one range, more than 10000")
                && e.contains("N from 2 to 10000"),
            "{e}"
        );
        let e = parse_values(Param::C1, "0.1..0.5:2.5").unwrap_err().to_string();
        assert!(e.contains("'2.5' is not a count ≥ 2"), "{e}");
    }

    #[test]
    fn a_value_given_twice_is_refused_by_its_place() {
        let e = parse_values(Param::Agents, "4,5,4.0").unwrap_err().to_string();
        assert!(
            e.contains("--agents") && e.contains("4 is given twice (values 1 and 3 of 3)"),
            "{e}"
        );
    }

    #[test]
    fn cells_enumerate_the_product_last_axis_fastest() {
        let mut g = Grid::default();
        g.set(Param::Graph, parse_values(Param::Graph, "star,circle").unwrap());
        g.set(Param::C2, parse_values(Param::C2, "0.001,0.01,0.1").unwrap());
        assert_eq!(g.len(), 6);
        assert_eq!(
            g.cell(1),
            vec![(Param::Graph, Value::Word("star".into())), (Param::C2, Value::Num(0.01))]
        );
        assert_eq!(
            g.cell(3),
            vec![(Param::Graph, Value::Word("circle".into())), (Param::C2, Value::Num(0.001))]
        );
        g.horizon_c2 = Some(5.0);
        let s = g.scenario(&Scenario::default(), 5).unwrap();
        assert_eq!((s.graph.to_string().as_str(), s.c2, s.t_end), ("circle", 0.1, 50.0));
        let mut g = Grid::default();
        g.set(Param::InitSpread, vec![Value::Num(0.3)]);
        assert!(g
            .scenario(&Scenario::default(), 0)
            .unwrap_err()
            .to_string()
            .contains("--init-spread"));
    }

    #[test]
    fn cells_whose_horizon_is_not_a_whole_step_are_told_unless_horizon_c2_set_it() {
        let base = Scenario { t_end: 1.0, checkpoints: 2, ..Scenario::default() };
        let mut g = Grid::default();
        g.set(Param::Dt, parse_values(Param::Dt, "0.3,0.25,0.4,0.45,0.35").unwrap());
        let cells = g.resolve_cells(&base).unwrap();
        let note = g.horizon_note(&base, &cells).unwrap().expect("four cells end early or late");
        assert!(
            note.starts_with("note: in 4 of 5 cells T is not a whole number of steps of dt"),
            "{note}"
        );
        assert!(note.contains(": cell 0 (dt = 0.3) ends at T = 0.9 for 1; cell 2 (dt = 0.4) ends at T = 1.2 for 1;"), "{note}");
        assert!(
            note.contains("cell 3 (dt = 0.45) ends at T = 0.9 for 1, and 1 more (sweep.csv"),
            "{note}"
        );
        g.set(Param::Dt, parse_values(Param::Dt, "0.25,0.5").unwrap());
        assert_eq!(g.horizon_note(&base, &g.resolve_cells(&base).unwrap()).unwrap(), None);
        // T = K/c2 is rounded by design: no note.
        let mut g = Grid { horizon_c2: Some(5.0), ..Grid::default() };
        g.set(Param::C2, parse_values(Param::C2, "0.3,0.7").unwrap());
        let base = Scenario { dt: 0.5, checkpoints: 2, ..Scenario::default() };
        let cells = g.resolve_cells(&base).unwrap();
        assert!(
            cells[0].horizon_note(5.0 / 0.3).is_some(),
            "16.67 is not a whole number of steps of 0.5"
        );
        assert_eq!(g.horizon_note(&base, &cells).unwrap(), None);
    }
}
