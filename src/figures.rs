//! The figures of a run directory (`ensemble plot DIR`, `--plot`) and the paper's two
//! figures (`ensemble figure paper-star|paper-circle`), built from what a run writes.

use crate::error::{show_num, Result};
use crate::plot::{self, Bars, FigureOptions, FormationPicture, Line, PhiChart, ProbabilityChart};
use crate::report::Summary;
use crate::rundir::RunDir;
use crate::scenario::Resolved;
use crate::stats::Accumulator;
use std::path::{Path, PathBuf};

/// Paths whose final positions the formation picture shows.
pub const FORMATION_FINALS: usize = 6;

fn planar(x: &[f64]) -> Vec<[f64; 2]> {
    x.chunks_exact(2).map(|p| [p[0], p[1]]).collect()
}

/// The formation picture of a 2-D run (None otherwise): `finals` are the first paths'
/// final states (flat), `trajectory` path 0's states at the checkpoints from t = 0 (the
/// `f64` reference's trace), `deterministic` where the noise-free run settled (when a(0)
/// is shared).
pub fn formation_picture(
    res: &Resolved,
    finals: &[Vec<f64>],
    trajectory: &[Vec<f64>],
    deterministic: Option<&[f64]>,
) -> Option<FormationPicture> {
    if res.system.dim() != 2 {
        return None;
    }
    Some(FormationPicture {
        targets: planar(&res.system.targets.b),
        edges: res.system.graph.edges().to_vec(),
        initial: trajectory.first().map(|a0| planar(a0)).unwrap_or_default(),
        deterministic: deterministic.map(planar),
        finals: finals.iter().map(|f| planar(f)).collect(),
        trajectory: trajectory.iter().map(|s| planar(s)).collect(),
    })
}

/// Hitting-time bars: the step histograms of each ε, merged into about 60 bars.
pub fn hit_time_bars(acc: &Accumulator, caption: &str) -> Bars {
    let mut bars = Vec::new();
    for (si, h) in acc.hits.iter().enumerate() {
        let group = h.counts.len().div_ceil(60).max(1);
        for (g, chunk) in h.counts.chunks(group).enumerate() {
            let lo = (g * group) as f64 * h.width as f64 * acc.dt;
            let hi = ((g * group + chunk.len()) as f64) * h.width as f64 * acc.dt;
            bars.push((si, lo, hi, chunk.iter().sum()));
        }
    }
    Bars {
        title: "First time Φ < ε".into(),
        caption: caption.into(),
        x_desc: "t".into(),
        log_x: false,
        series: acc.eps.iter().map(|&e| format!("ε = {}", show_num(e))).collect(),
        bars,
    }
}

/// Final-Φ bars: the log histogram in tenths of a decade, over the range that has counts.
pub fn final_phi_bars(acc: &Accumulator, caption: &str) -> Bars {
    let h = &acc.final_phi;
    let group = (h.per_decade / 10).max(1) as usize;
    // The groups from the first with a count to the last (the lowest one when none has).
    let (first, counts) = h.span();
    let groups = first / group..=(first + counts.len().max(1) - 1) / group;
    let bars: Vec<(usize, f64, f64, u64)> = groups
        .map(|g| {
            let bins = g * group..((g + 1) * group).min(h.n_bins());
            (0, h.edge(bins.start), h.edge(bins.end), bins.map(|k| h.count(k)).sum())
        })
        .collect();
    Bars {
        title: "Φ(T) over the ensemble".into(),
        caption: caption.into(),
        x_desc: "Φ(T) (log bins, 10 per decade)".into(),
        log_x: true,
        series: vec![crate::error::counted(acc.ok(), "path")],
        bars,
    }
}

/// A run's figure caption: its scenario, and where its step is too long for the targets
/// (`summary.json`'s `unstable_step`), that too, so that a figure drawn from a `--quiet`
/// run still says it.
fn caption(s: &Summary) -> String {
    let sc = &s.scenario;
    let mut c = format!(
        "{} (N = {}), c1 = {}, c2 = {}, schedule {}, dt = {}, T = {}, {}, seed {}, {}",
        sc.graph,
        sc.agents.unwrap_or(0),
        show_num(sc.c1),
        show_num(sc.c2),
        sc.schedule,
        show_num(s.run.dt),
        crate::error::show_rounded(s.run.t_end),
        crate::error::counted(s.run.paths_completed, "path"),
        s.run.seed,
        s.backend.kind
    );
    if let Some(u) = &s.unstable_step {
        c += &format!(
            "; dt too long for the targets (2/λ_max = {})",
            crate::error::show_in_digits(u.stable_below, 3)
        );
    }
    c
}

/// The figures of a run directory ([`plot_run`]), each `NAME.png` and/or `NAME.svg` (as
/// `--format` asks) with its numbers in `NAME.csv`; `formation` only where the run wrote
/// `formation.json`.
pub const RUN_FIGURES: [&str; 5] =
    ["phi_band", "convergence", "hit_times", "final_phi", "formation"];

/// Draws every figure of a run directory into it and adds them to its manifest; returns
/// the files written. Where one cannot be drawn (a full disk), those drawn before it are
/// added too, so that a later run in the directory removes them with the rest of this one.
pub fn plot_run(dir: &RunDir, opts: &FigureOptions) -> Result<Vec<PathBuf>> {
    let drawn = draw_run(dir, opts);
    let files: Vec<PathBuf> = match &drawn {
        Ok(files) => files.clone(),
        Err(_) => RUN_FIGURES
            .iter()
            .flat_map(|n| ["png", "svg", "csv"].map(|ext| dir.file(&format!("{n}.{ext}"))))
            .filter(|f| f.is_file())
            .collect(),
    };
    let listed = dir.add_to_manifest(&files);
    drawn.and_then(|files| listed.map(|()| files))
}

/// Draws the figures of [`plot_run`]; returns the files written.
fn draw_run(dir: &RunDir, opts: &FigureOptions) -> Result<Vec<PathBuf>> {
    let summary = dir.read_summary()?;
    let acc = dir.read_stats()?;
    let band = dir.read_timeseries()?;
    let formation = dir.read_formation()?;
    let dir = dir.path();
    let cap = caption(&summary);
    let [band_name, convergence, hit_times, final_phi, formation_name] = RUN_FIGURES;
    let mut files = Vec::new();
    files.extend(plot::phi_chart(
        dir,
        band_name,
        &PhiChart {
            title: "Φ(t) over the ensemble".into(),
            caption: cap.clone(),
            band,
            lines: vec![],
        },
        opts,
    )?);
    let rows = summary
        .convergence
        .iter()
        .map(|c| [c.eps, c.probability, c.wilson95[0], c.wilson95[1]])
        .collect();
    let chart = ProbabilityChart {
        title: "Convergence probability".into(),
        caption: cap.clone(),
        x_desc: "ε".into(),
        y_desc: "P(Φ(T) < ε)".into(),
        log_x: true,
        series: vec![("probability with 95% Wilson interval".into(), rows)],
        x_labels: vec![],
    };
    files.extend(plot::probability_chart(dir, convergence, &chart, opts)?);
    files.extend(plot::bars_chart(dir, hit_times, &hit_time_bars(&acc, &cap), opts)?);
    files.extend(plot::bars_chart(dir, final_phi, &final_phi_bars(&acc, &cap), opts)?);
    if let Some(f) = formation {
        files.extend(plot::formation_chart(dir, formation_name, &f, "The formation", &cap, opts)?);
    }
    Ok(files)
}

/// The two curves of the paper's figures, at the run's checkpoints.
pub struct PaperCurves<'a> {
    /// Φ of one annealed sample path (path 0).
    pub sample_path: &'a [f32],
    /// Φ of the deterministic solution (RK4).
    pub deterministic: &'a [f64],
}

/// The paper's Figure 1 (`star`) or 2 (`circle`): Φ(t) of the deterministic solution,
/// one annealed sample path (path 0), and the ensemble's median and bands.
pub fn paper_figure(
    res: &Resolved,
    summary: &Summary,
    acc: &Accumulator,
    curves: &PaperCurves<'_>,
    dir: &Path,
    name: &str,
    opts: &FigureOptions,
) -> Result<Vec<PathBuf>> {
    let times = res.grid.checkpoint_times();
    let band: Vec<[f64; 6]> = acc
        .checkpoints
        .iter()
        .zip(&times)
        .map(|(cp, &t)| {
            let q = |p: f64| cp.phi.quantile(p, cp.min, cp.max);
            [t, q(0.05), q(0.25), q(0.5), q(0.75), q(0.95)]
        })
        .collect();
    let figure = if res.system.graph.name() == "star" { 1 } else { 2 };
    let chart = PhiChart {
        title: format!(
            "Figure {figure}: |p(t) − q|² on the {}, from INIT1",
            res.system.graph.name()
        ),
        caption: caption(summary),
        band,
        lines: vec![
            Line {
                label: "deterministic (RK4)".into(),
                color: (40, 150, 70),
                points: times.iter().zip(curves.deterministic).map(|(&t, &p)| (t, p)).collect(),
                width: 3,
            },
            Line {
                label: "one annealed path".into(),
                color: (200, 40, 40),
                points: times
                    .iter()
                    .zip(curves.sample_path)
                    .map(|(&t, &p)| (t, p as f64))
                    .collect(),
                width: 1,
            },
        ],
    };
    plot::phi_chart(dir, name, &chart, opts)
}

fn sweep_column(p: crate::sweep::Param) -> &'static str {
    use crate::sweep::Param::*;
    match p {
        Graph => "graph",
        Agents => "agents",
        Dim => "dim",
        Schedule => "schedule",
        C1 => "c1",
        C2 => "c2",
        InitSpread => "init",
        Dt => "dt",
        Scheme => "scheme",
        TEnd => "t_end",
    }
}

/// Refuses a `--plot-eps` that is not one of the sweep's thresholds `eps` (its plot would
/// have no points).
pub fn check_plot_eps(plot_eps: Option<f64>, eps: &[f64]) -> Result<()> {
    match plot_eps {
        Some(e) if !eps.contains(&e) => Err(crate::Error::invalid(
            "--plot-eps",
            format!("{} is not one of the sweep's thresholds", crate::error::show_num(e)),
            format!(
                "one of --eps: {}",
                eps.iter().map(|e| crate::error::show_num(*e)).collect::<Vec<_>>().join(", ")
            ),
        )),
        _ => Ok(()),
    }
}

/// The caption's note on the cells whose dt is too long for their targets to hold (their
/// `unstable_step` is true): empty when none is, or the file predates the column.
fn unstable_cells_note(header: &[&str], rows: &[Vec<&str>]) -> String {
    let col = |name: &str| header.iter().position(|h| *h == name);
    let (Some(u), Some(c)) = (col("unstable_step"), col("cell")) else { return String::new() };
    let all: std::collections::BTreeSet<&str> = rows.iter().map(|r| r[c]).collect();
    let unstable: std::collections::BTreeSet<&str> =
        rows.iter().filter(|r| r[u] == "true").map(|r| r[c]).collect();
    match unstable.len() {
        0 => String::new(),
        n => format!("; {n} of {} cells: dt too long for the targets", all.len()),
    }
}

/// The sweep's plot (`sweep_plot.{png,svg,csv}`): P(Φ(T) < ε) against the first numeric swept parameter, one line per
/// combination of the other swept values, with the 95% intervals.
pub fn plot_sweep(
    dir: &Path,
    grid: &crate::sweep::Grid,
    plot_eps: Option<f64>,
    opts: &FigureOptions,
) -> Result<Vec<PathBuf>> {
    let rd = RunDir::open(dir, "sweep DIR")?;
    let text = rd.read("sweep.csv")?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let col = |name: &str| {
        header.iter().position(|h| *h == name).ok_or_else(|| {
            RunDir::malformed_at(dir, "sweep DIR", "sweep.csv", 1, format!("no column '{name}'"))
        })
    };
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    // Every row as wide as the header, so that the columns below index every row (a
    // damaged file handed to `ensemble plot`).
    if let Some(k) = rows.iter().position(|r| r.len() != header.len()) {
        return Err(RunDir::malformed_at(
            dir,
            "sweep DIR",
            "sweep.csv",
            k + 2,
            "malformed row (wrong number of columns)",
        ));
    }
    let eps_col = col("eps")?;
    let mut eps_values: Vec<f64> = Vec::new();
    for e in rows.iter().filter_map(|r| r[eps_col].parse::<f64>().ok()) {
        if !eps_values.contains(&e) {
            eps_values.push(e);
        }
    }
    if !eps_values.is_empty() {
        check_plot_eps(plot_eps, &eps_values)?;
    }
    let eps = plot_eps
        .or_else(|| eps_values.iter().copied().find(|&e| e == 0.01))
        .or_else(|| eps_values.first().copied())
        .ok_or_else(|| RunDir::malformed_at(dir, "sweep DIR", "sweep.csv", 0, "no rows"))?;
    let swept: Vec<_> = grid.axes.iter().filter(|(_, v)| v.len() > 1).map(|(p, _)| *p).collect();
    let numeric: Vec<_> = swept.iter().copied().filter(|p| p.numeric()).collect();
    // Against the first numeric parameter; with none, over the values of the first
    // categorical one (graphs, schedules, schemes).
    let Some(&x_param) = numeric.first().or(swept.first()) else {
        return Ok(Vec::new()); // one cell: nothing to plot against
    };
    if numeric.len() == 2 && swept.len() == 2 {
        return plot_sweep_heatmap(dir, &header, &rows, eps, eps_col, numeric[0], numeric[1], opts);
    }
    let xc = col(sweep_column(x_param))?;
    // The categories in the grid's order.
    let x_labels: Vec<String> = if x_param.numeric() {
        Vec::new()
    } else {
        grid.axes
            .iter()
            .find(|(p, _)| *p == x_param)
            .map(|(_, v)| v.iter().map(|v| v.to_string()).collect())
            .unwrap_or_default()
    };
    let (pc, lo, hi) = (col("probability")?, col("wilson95_lo")?, col("wilson95_hi")?);
    let others: Vec<usize> = swept
        .iter()
        .filter(|p| **p != x_param)
        .map(|p| col(sweep_column(*p)))
        .collect::<Result<_>>()?;
    let x_of = |r: &[&str]| -> f64 {
        let v = r[xc];
        if x_param.numeric() {
            v.rsplit(':').next().unwrap_or(v).parse().unwrap_or(f64::NAN)
        } else {
            x_labels.iter().position(|l| l == v).map_or(f64::NAN, |k| k as f64)
        }
    };
    let mut series: Vec<(String, Vec<[f64; 4]>)> = Vec::new();
    for r in rows.iter().filter(|r| r[eps_col].parse::<f64>().ok() == Some(eps)) {
        let name = if others.is_empty() {
            format!("ε = {}", show_num(eps))
        } else {
            others.iter().map(|&c| format!("{}={}", header[c], r[c])).collect::<Vec<_>>().join("; ")
        };
        let p = |c: usize| r[c].parse::<f64>().unwrap_or(f64::NAN);
        let point = [x_of(r), p(pc), p(lo), p(hi)];
        match series.iter_mut().find(|(n, _)| *n == name) {
            Some((_, v)) => v.push(point),
            None => series.push((name, vec![point])),
        }
    }
    let xs: Vec<f64> = series.iter().flat_map(|(_, v)| v.iter().map(|p| p[0])).collect();
    let (xmin, xmax) =
        xs.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
    let chart = ProbabilityChart {
        title: format!("P(Φ(T) < {eps}) against {}", x_param.name()),
        caption: format!(
            "sweep of {}; 95% Wilson intervals; common random numbers across cells{}",
            swept.iter().map(|p| p.name()).collect::<Vec<_>>().join(" × "),
            unstable_cells_note(&header, &rows)
        ),
        x_desc: x_param.name().into(),
        y_desc: format!("P(Φ(T) < {eps})"),
        log_x: x_param.numeric() && xmin > 0.0 && xmax / xmin >= 20.0,
        series,
        x_labels,
    };
    plot::probability_chart(dir, "sweep_plot", &chart, opts)
}

/// The sweep of two numeric parameters as a heatmap of P(Φ(T) < ε).
#[allow(clippy::too_many_arguments)]
fn plot_sweep_heatmap(
    dir: &Path,
    header: &[&str],
    rows: &[Vec<&str>],
    eps: f64,
    eps_col: usize,
    px: crate::sweep::Param,
    py: crate::sweep::Param,
    opts: &FigureOptions,
) -> Result<Vec<PathBuf>> {
    let col = |name: &str| {
        header.iter().position(|h| *h == name).ok_or_else(|| {
            RunDir::malformed_at(dir, "sweep DIR", "sweep.csv", 1, format!("no column '{name}'"))
        })
    };
    let (xc, yc) = (col(sweep_column(px))?, col(sweep_column(py))?);
    let (pc, lo, hi) = (col("probability")?, col("wilson95_lo")?, col("wilson95_hi")?);
    let value = |v: &str| v.rsplit(':').next().unwrap_or(v).parse::<f64>().unwrap_or(f64::NAN);
    let mut xs: Vec<f64> = Vec::new();
    let mut ys: Vec<f64> = Vec::new();
    let selected: Vec<&Vec<&str>> =
        rows.iter().filter(|r| r[eps_col].parse::<f64>().ok() == Some(eps)).collect();
    for r in &selected {
        let (x, y) = (value(r[xc]), value(r[yc]));
        if !xs.contains(&x) {
            xs.push(x);
        }
        if !ys.contains(&y) {
            ys.push(y);
        }
    }
    let mut cells = vec![vec![[f64::NAN; 3]; xs.len()]; ys.len()];
    for r in &selected {
        let xi = xs.iter().position(|&v| v == value(r[xc])).unwrap_or(0);
        let yi = ys.iter().position(|&v| v == value(r[yc])).unwrap_or(0);
        let p = |c: usize| r[c].parse::<f64>().unwrap_or(f64::NAN);
        cells[yi][xi] = [p(pc), p(lo), p(hi)];
    }
    let chart = plot::Heatmap {
        title: format!("P(Φ(T) < {eps})"),
        caption: format!(
            "sweep of {} × {}; 95% intervals in sweep_plot.csv; common random numbers across cells{}",
            px.name(),
            py.name(),
            unstable_cells_note(header, rows)
        ),
        x_desc: px.name().into(),
        y_desc: py.name().into(),
        xs,
        ys,
        cells,
    };
    plot::heatmap_chart(dir, "sweep_plot", &chart, opts)
}
