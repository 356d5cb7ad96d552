//! Pictures of ensemble results (plotters), as PNG and SVG, each with the CSV of the
//! numbers it plots beside it. Text is drawn with the DejaVu Sans font embedded in the
//! binary (the `dejavu` crate; its licence is the Bitstream Vera/DejaVu licence), so PNGs
//! render on a machine without any system fonts.

use crate::error::{Error, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::Once;

/// Image formats.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// PNG only.
    Png,
    /// SVG only.
    Svg,
    /// Both (default).
    #[default]
    Both,
}

impl Format {
    fn extensions(self) -> &'static [&'static str] {
        match self {
            Format::Png => &["png"],
            Format::Svg => &["svg"],
            Format::Both => &["png", "svg"],
        }
    }
}

/// Size and format of the figures.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FigureOptions {
    /// Width in pixels (default: 900).
    pub width: u32,
    /// Height in pixels (default: 560).
    pub height: u32,
    /// Formats (default: both).
    pub format: Format,
}

impl Default for FigureOptions {
    fn default() -> Self {
        FigureOptions { width: 900, height: 560, format: Format::Both }
    }
}

static FONTS: Once = Once::new();

/// Registers the embedded font as plotters' `sans-serif` (once per process).
pub fn init_fonts() {
    FONTS.call_once(|| {
        for style in [FontStyle::Normal, FontStyle::Bold, FontStyle::Italic, FontStyle::Oblique] {
            let bytes = match style {
                FontStyle::Bold => dejavu::sans::bold(),
                FontStyle::Italic | FontStyle::Oblique => dejavu::sans::oblique(),
                FontStyle::Normal => dejavu::sans::regular(),
            };
            // The bytes are a valid TTF shipped by the crate.
            let _ = plotters::style::register_font("sans-serif", style, bytes);
        }
    });
}

fn plot_err<E: std::error::Error>(e: E) -> Error {
    Error::Plot(e.to_string())
}

/// Renders one figure into `dir/name.{png,svg}` (each format requested), drawing into a
/// temporary file that is renamed into place (and removed when drawing or renaming fails,
/// e.g. on a full disk); evaluates to the paths written.
macro_rules! render {
    ($dir:expr, $name:expr, $opts:expr, |$root:ident| $body:expr) => {{
        init_fonts();
        (|| {
            let mut written: Vec<PathBuf> = Vec::new();
            for ext in $opts.format.extensions() {
                let path = $dir.join(format!("{}.{}", $name, ext));
                let tmp = $dir.join(format!(".{}.{}.tmp.{}", $name, std::process::id(), ext));
                let size = ($opts.width, $opts.height);
                let drawn: Result<()> = if *ext == "png" {
                    let $root = BitMapBackend::new(&tmp, size).into_drawing_area();
                    $body
                } else {
                    let $root = SVGBackend::new(&tmp, size).into_drawing_area();
                    $body
                };
                // Name the file: plotters' own message does not (a full disk, say).
                let drawn = drawn.map_err(|e| match e {
                    Error::Plot(m) => Error::Plot(format!("cannot draw {}: {m}", path.display())),
                    e => e,
                });
                let placed = drawn.and_then(|()| {
                    std::fs::rename(&tmp, &path).map_err(|source| Error::Io {
                        field: "plot".into(),
                        path: path.clone(),
                        err: source,
                    })
                });
                if let Err(e) = placed {
                    let _ = std::fs::remove_file(&tmp);
                    return Err(e);
                }
                written.push(path);
            }
            Ok::<Vec<PathBuf>, Error>(written)
        })()
    }};
}

/// The frame every chart shares: a white page, the chart above a 28-pixel caption strip,
/// drawn by `body` into the upper area.
fn framed<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    caption: &str,
    body: impl FnOnce(&DrawingArea<DB, Shift>) -> Result<()>,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(plot_err)?;
    let h = root.dim_in_pixel().1;
    let (upper, lower) = root.split_vertically(h.saturating_sub(28));
    body(&upper)?;
    lower
        .draw_text(caption, &("sans-serif", 14).into_text_style(&lower), (12, 6))
        .map_err(plot_err)?;
    root.present().map_err(plot_err)?;
    Ok(())
}

/// The legend every chart shares, at `position`.
fn draw_legend<'a, DB: DrawingBackend + 'a, CT: plotters::coord::CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(plot_err)
}

/// Writes a chart's numbers as `dir/name.csv` beside its pictures; returns every file.
fn with_csv(
    dir: &Path,
    name: &str,
    csv: &str,
    pictures: Result<Vec<PathBuf>>,
) -> Result<Vec<PathBuf>> {
    let mut files = pictures?;
    let path = dir.join(format!("{name}.csv"));
    write_csv(&path, csv)?;
    files.push(path);
    Ok(files)
}

/// A line on a chart.
#[derive(Clone, Debug, PartialEq)]
pub struct Line {
    /// Legend text.
    pub label: String,
    /// RGB colour.
    pub color: (u8, u8, u8),
    /// Points (x, y).
    pub points: Vec<(f64, f64)>,
    /// Stroke width.
    pub width: u32,
}

/// The Φ(t) chart: a 5–95% band, the 25–75% band, the median, and extra lines, on a
/// logarithmic Φ axis.
#[derive(Clone, Debug, PartialEq)]
pub struct PhiChart {
    /// Title.
    pub title: String,
    /// Caption under the chart (the constants).
    pub caption: String,
    /// Per checkpoint: t, q05, q25, q50, q75, q95.
    pub band: Vec<[f64; 6]>,
    /// Extra lines (deterministic solution, a sample path).
    pub lines: Vec<Line>,
}

/// A chart's builder in the figures' shared frame: `title` above, the same margins, and
/// label areas of `x_area` and `y_area` pixels.
fn chart_frame<'a, 'b, DB: DrawingBackend>(
    upper: &'a DrawingArea<DB, Shift>,
    title: &'b str,
    x_area: u32,
    y_area: u32,
) -> ChartBuilder<'a, 'b, DB> {
    let mut b = ChartBuilder::on(upper);
    b.caption(title, ("sans-serif", 22))
        .margin(12)
        .margin_right(28)
        .x_label_area_size(x_area)
        .y_label_area_size(y_area);
    b
}

/// Plotters' default light-line limit, kept on linear axes.
const LINEAR_LIGHT_LINES: usize = 10;

/// Plotters' default number of labels on an axis (its mesh's `x_labels`, `y_labels`).
const MESH_LABELS: usize = 11;

/// The light-line limit (the mesh's `x_max_light_lines`) for a log axis from `lo` to
/// `hi` with [`MESH_LABELS`] labels: plotters' default of 10 gives an axis spanning less
/// than two decades 99 evenly spaced light lines per decade (a dark smear towards each
/// decade's top) where 9 are meant (2, 3, …, 9 × 10^k); wider axes keep the default.
fn log_light_lines(lo: f64, hi: f64) -> usize {
    // Plotters draws 10^k − 1 light lines per decade, 10^k the largest power of ten at
    // most 1 + (labels·limit − d)/d, d the whole decades spanned (at least 1).
    let d = ((hi / lo).log10().abs().floor() as usize).max(1);
    ((100 * d - 1) / MESH_LABELS).min(10)
}

/// A log axis over the positive finite `values`: from the decade at or below the smallest
/// to the one at or above the largest (at least one decade), widened by a part in 10^9 at
/// each end so that plotters, which finds its ticks from `ln` quotients, puts one at both
/// decades (at exactly 1e-3 it started at 1e-2). Plotters draws no tick below 2.2e-16.
fn log_range(values: impl Iterator<Item = f64>) -> std::ops::Range<f64> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite() && *v > 0.0) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return 1e-3..1.0;
    }
    let lo = 10f64.powf(lo.log10().floor());
    let hi = 10f64.powf(hi.log10().ceil()).max(lo * 10.0);
    lo_within_log_span(lo, hi) * (1.0 - 1e-9)..hi * (1.0 + 1e-9)
}

/// The most decades a log axis spans: plotters counts an axis' decades from the quotient
/// hi/lo, and where that overflowed f64 (more than 308 decades, e.g. 1e-320..1) it looped
/// for ever (`LogCoord::key_points`).
const LOG_AXIS_MAX_DECADES: i32 = 300;

/// The low end of a log axis from `lo` to `hi`, raised where it would span more than
/// [`LOG_AXIS_MAX_DECADES`] or be subnormal.
fn lo_within_log_span(lo: f64, hi: f64) -> f64 {
    lo.max(hi * 10f64.powi(-LOG_AXIS_MAX_DECADES)).max(f64::MIN_POSITIVE)
}

/// A tick value in at most three significant digits, without binary noise ("0.3", not
/// "0.30000000000000004"): fixed notation from 0.001 to 9999, exponent form outside.
fn short_number(v: f64) -> String {
    number_in_digits(v, 3)
}

/// `v` rounded to `digits` significant digits, trailing zeros dropped (see
/// [`short_number`]).
fn number_in_digits(v: f64, digits: usize) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let digits = digits.max(1);
    let e = v.abs().log10().floor() as i32;
    if (-3..=3).contains(&e) {
        trim_zeros(&format!("{:.*}", (digits as i32 - 1 - e).max(0) as usize, v)).to_string()
    } else {
        let s = format!("{:.*e}", digits - 1, v);
        let (m, x) = s.split_once('e').unwrap_or((&s, "0"));
        format!("{}e{x}", trim_zeros(m))
    }
}

/// A decimal without the zeros after its last significant digit (and without a bare
/// point): "0.300" → "0.3", "5.00" → "5"; a number without a point is left alone.
fn trim_zeros(s: &str) -> &str {
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.')
    } else {
        s
    }
}

/// The label of a tick on a linear axis: plotters' ticks are round numbers, so nine
/// decimals hold them exactly; the zeros after them are dropped ("500", not "500.0").
fn linear_tick_label(v: f64) -> String {
    if v != 0.0 && v.abs() < 1e-6 {
        return short_number(v);
    }
    let s = format!("{v:.9}");
    let s = trim_zeros(&s);
    if s == "-0" {
        "0".into()
    } else {
        s.into()
    }
}

/// The label of slot k at a tick on its centre `k + centre`, nothing at other ticks (the
/// mesh puts its ticks where it likes): for categories and heatmap cells.
fn slot_label(v: f64, centre: f64, labels: &[String]) -> String {
    let k = (v - centre).round();
    if (v - centre - k).abs() < 1e-6 && k >= 0.0 && (k as usize) < labels.len() {
        labels[k as usize].clone()
    } else {
        String::new()
    }
}

/// Labels for grid values: as short as [`short_number`], with more digits where that
/// would give two different values the same label (a sweep's 1e-4..1e-1:log:7 holds
/// 0.0031622776601683794, which does not fit beside the axis; its label is 0.00316).
fn distinct_labels(values: &[f64]) -> Vec<String> {
    use std::collections::HashSet;
    let different = values.iter().map(|v| v.to_bits()).collect::<HashSet<_>>().len();
    for digits in 3..17 {
        let labels: Vec<String> = values.iter().map(|v| number_in_digits(*v, digits)).collect();
        if labels.iter().collect::<HashSet<_>>().len() == different {
            return labels;
        }
    }
    values.iter().map(|v| format!("{v}")).collect()
}

/// 1, 2 or 5 times a power of ten (within rounding).
fn is_one_two_five(v: f64) -> bool {
    if !(v.is_finite() && v > 0.0) {
        return false;
    }
    let m = v / 10f64.powf(v.log10().floor());
    [1.0, 2.0, 5.0, 10.0].iter().any(|k| (m - k).abs() < 1e-6 * k)
}

/// The label of a tick at `v` on a logarithmic axis over `lo..hi`. Plotters puts a tick at
/// every digit of a decade, whose labels run into each other near the decade's end; where
/// the range holds at least two ticks at 1, 2 or 5 times a power of ten only those are
/// labelled.
fn log_tick_label(v: f64, lo: f64, hi: f64) -> String {
    let (lo, hi) = (lo.min(hi), lo.max(hi));
    let few = if lo > 0.0 && hi.is_finite() {
        let mut n = 0;
        for k in (lo.log10().floor() as i32)..=(hi.log10().ceil() as i32) {
            n += [1.0, 2.0, 5.0]
                .iter()
                .filter(|m| (lo..=hi).contains(&(*m * 10f64.powi(k))))
                .count();
        }
        n < 2
    } else {
        true
    };
    if few || is_one_two_five(v) {
        short_number(v)
    } else {
        String::new()
    }
}

fn draw_phi_chart<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, c: &PhiChart) -> Result<()>
where
    DB::ErrorType: 'static,
{
    framed(root, &c.caption, |upper| {
        let t_max = c
            .band
            .iter()
            .map(|r| r[0])
            .chain(c.lines.iter().flat_map(|l| l.points.iter().map(|p| p.0)))
            .fold(0f64, f64::max)
            .max(1e-9);
        let y = log_range(
            c.band
                .iter()
                .flat_map(|r| r[1..].to_vec())
                .chain(c.lines.iter().flat_map(|l| l.points.iter().map(|p| p.1))),
        );
        let mut chart = chart_frame(upper, &c.title, 40, 70)
            .build_cartesian_2d(0f64..t_max, y.clone().log_scale())
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc("t")
            .y_desc("Φ = |p(t) − q|²")
            .x_label_formatter(&|v| linear_tick_label(*v))
            .y_label_formatter(&|v| log_tick_label(*v, y.start, y.end))
            .y_max_light_lines(log_light_lines(y.start, y.end))
            .draw()
            .map_err(plot_err)?;
        let clamp = |v: f64| v.max(y.start).min(y.end);
        let band = |lo: usize, hi: usize| -> Vec<(f64, f64)> {
            let mut pts: Vec<(f64, f64)> =
                c.band.iter().filter(|r| r[lo].is_finite()).map(|r| (r[0], clamp(r[hi]))).collect();
            pts.extend(
                c.band.iter().rev().filter(|r| r[lo].is_finite()).map(|r| (r[0], clamp(r[lo]))),
            );
            pts
        };
        if !c.band.is_empty() {
            chart
                .draw_series(std::iter::once(Polygon::new(
                    band(1, 5),
                    RGBColor(70, 110, 200).mix(0.18).filled(),
                )))
                .map_err(plot_err)?
                .label("ensemble 5–95%")
                .legend(|(x, y)| {
                    Rectangle::new(
                        [(x, y - 5), (x + 18, y + 5)],
                        RGBColor(70, 110, 200).mix(0.18).filled(),
                    )
                });
            chart
                .draw_series(std::iter::once(Polygon::new(
                    band(2, 4),
                    RGBColor(70, 110, 200).mix(0.35).filled(),
                )))
                .map_err(plot_err)?
                .label("ensemble 25–75%")
                .legend(|(x, y)| {
                    Rectangle::new(
                        [(x, y - 5), (x + 18, y + 5)],
                        RGBColor(70, 110, 200).mix(0.35).filled(),
                    )
                });
            let blue = RGBColor(30, 60, 160);
            chart
                .draw_series(LineSeries::new(
                    c.band.iter().filter(|r| r[3].is_finite()).map(|r| (r[0], clamp(r[3]))),
                    blue.stroke_width(2),
                ))
                .map_err(plot_err)?
                .label("ensemble median")
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], blue.stroke_width(2))
                });
        }
        for l in &c.lines {
            let col = RGBColor(l.color.0, l.color.1, l.color.2);
            let w = l.width;
            chart
                .draw_series(LineSeries::new(
                    l.points.iter().filter(|p| p.1.is_finite()).map(|p| (p.0, clamp(p.1))),
                    col.stroke_width(w),
                ))
                .map_err(plot_err)?
                .label(l.label.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], col.stroke_width(w))
                });
        }
        draw_legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        Ok(())
    })
}

/// A column name from a legend label: lowercase ASCII words joined by `_`.
fn csv_name(label: &str) -> String {
    let mapped: String = label
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c.to_ascii_lowercase() } else { ' ' })
        .collect();
    mapped.split_whitespace().collect::<Vec<_>>().join("_")
}

fn write_csv(path: &Path, text: &str) -> Result<()> {
    crate::rundir::write_atomic(path, text.as_bytes())
}

fn num(x: f64) -> String {
    if x.is_finite() {
        format!("{x:e}")
    } else {
        String::new()
    }
}

/// Writes the Φ chart as `name.{png,svg}` and its numbers as `name.csv`
/// (`t,q05,q25,q50,q75,q95` and one column per extra line, on the band's times).
pub fn phi_chart(
    dir: &Path,
    name: &str,
    c: &PhiChart,
    opts: &FigureOptions,
) -> Result<Vec<PathBuf>> {
    let mut csv = String::from("t,q05,q25,q50,q75,q95");
    for l in &c.lines {
        csv += &format!(",{}", csv_name(&l.label));
    }
    csv.push('\n');
    for (k, r) in c.band.iter().enumerate() {
        csv += &format!(
            "{},{},{},{},{},{}",
            crate::error::show_time(r[0]),
            num(r[1]),
            num(r[2]),
            num(r[3]),
            num(r[4]),
            num(r[5])
        );
        for l in &c.lines {
            csv += &format!(",{}", l.points.get(k).map_or(String::new(), |p| num(p.1)));
        }
        csv.push('\n');
    }
    with_csv(dir, name, &csv, render!(dir, name, opts, |root| draw_phi_chart(root, c)))
}

/// Probabilities with their 95% intervals against a parameter, one line per series:
/// convergence against ε, or a sweep's probability against the swept parameter.
#[derive(Clone, Debug, PartialEq)]
pub struct ProbabilityChart {
    /// Title.
    pub title: String,
    /// Caption.
    pub caption: String,
    /// x axis label.
    pub x_desc: String,
    /// y axis label.
    pub y_desc: String,
    /// Logarithmic x axis.
    pub log_x: bool,
    /// (name, rows of [x, probability, low, high]).
    pub series: Vec<(String, Vec<[f64; 4]>)>,
    /// For a categorical x (graphs, schedules, schemes): the categories, row x = k
    /// standing for `x_labels[k]`, drawn as markers with their intervals, unjoined
    /// (empty: x is a number).
    pub x_labels: Vec<String>,
}

/// The probability chart over categories: one slot per label, each series' markers and
/// intervals side by side within the slot.
fn draw_probability_categories<DB: DrawingBackend>(
    upper: &DrawingArea<DB, Shift>,
    c: &ProbabilityChart,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let n = c.x_labels.len() as i32;
    let mut chart = chart_frame(upper, &c.title, 40, 60)
        .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), 0f64..1.0)
        .map_err(plot_err)?;
    let label = |x: &f64| slot_label(*x, 0.0, &c.x_labels);
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(4 * c.x_labels.len() + 1)
        .x_label_formatter(&label)
        .x_desc(c.x_desc.as_str())
        .y_desc(c.y_desc.as_str())
        .draw()
        .map_err(plot_err)?;
    // Each series a little apart within the slot, so that intervals do not overlap.
    let m = c.series.len().max(1) as f64;
    let offset = |si: usize| if m > 1.0 { (si as f64 / (m - 1.0) - 0.5) * 0.4 } else { 0.0 };
    for (si, (name, rows)) in c.series.iter().enumerate() {
        let (r, g, b) = PALETTE[si % PALETTE.len()];
        let col = RGBColor(r, g, b);
        let dx = offset(si);
        chart
            .draw_series(rows.iter().map(|r| {
                ErrorBar::new_vertical(r[0] + dx, r[2], r[1], r[3], col.stroke_width(2), 10)
            }))
            .map_err(plot_err)?;
        chart
            .draw_series(rows.iter().map(|r| Circle::new((r[0] + dx, r[1]), 5, col.filled())))
            .map_err(plot_err)?
            .label(name.as_str())
            .legend(move |(x, y)| Circle::new((x + 9, y), 5, col.filled()));
    }
    draw_legend(&mut chart, SeriesLabelPosition::UpperLeft)
}

fn draw_probability_in<
    DB: DrawingBackend,
    X: Ranged<ValueType = f64> + plotters::coord::ranged1d::ValueFormatter<f64>,
>(
    upper: &DrawingArea<DB, Shift>,
    c: &ProbabilityChart,
    x: X,
    x_label: &dyn Fn(&f64) -> String,
    x_light_lines: usize,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let mut chart =
        chart_frame(upper, &c.title, 40, 60).build_cartesian_2d(x, 0f64..1.0).map_err(plot_err)?;
    let mut mesh = chart.configure_mesh();
    mesh.x_desc(c.x_desc.as_str()).y_desc(c.y_desc.as_str());
    mesh.x_label_formatter(x_label).x_max_light_lines(x_light_lines);
    mesh.draw().map_err(plot_err)?;
    for (si, (name, rows)) in c.series.iter().enumerate() {
        let (r, g, b) = PALETTE[si % PALETTE.len()];
        let col = RGBColor(r, g, b);
        chart
            .draw_series(
                rows.iter().map(|r| {
                    ErrorBar::new_vertical(r[0], r[2], r[1], r[3], col.stroke_width(2), 10)
                }),
            )
            .map_err(plot_err)?;
        chart
            .draw_series(
                LineSeries::new(rows.iter().map(|r| (r[0], r[1])), col.stroke_width(2))
                    .point_size(4),
            )
            .map_err(plot_err)?
            .label(name.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], col.stroke_width(2)));
    }
    draw_legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
    Ok(())
}

fn draw_probability<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    c: &ProbabilityChart,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    framed(root, &c.caption, |upper| {
        if !c.x_labels.is_empty() {
            return draw_probability_categories(upper, c);
        }
        let xs = || c.series.iter().flat_map(|(_, r)| r.iter().map(|r| r[0]));
        if c.log_x {
            let x = log_range(xs());
            let (lo, hi) = (x.start / 2.0, x.end * 2.0);
            let label = |v: &f64| log_tick_label(*v, lo, hi);
            let x = plotters::coord::combinators::LogCoord::<f64>::from((lo..hi).log_scale());
            let told = off_axis_told(c, lo);
            draw_probability_in(
                upper,
                told.as_ref().unwrap_or(c),
                x,
                &label,
                log_light_lines(lo, hi),
            )?;
        } else {
            let lo = xs().fold(f64::INFINITY, f64::min);
            let hi = xs().fold(f64::NEG_INFINITY, f64::max);
            let (lo, hi) = if lo.is_finite() && hi > lo {
                (lo, hi)
            } else if lo.is_finite() {
                (lo - 1.0, lo + 1.0)
            } else {
                (0.0, 1.0)
            };
            let pad = 0.05 * (hi - lo);
            let x = plotters::coord::types::RangedCoordf64::from((lo - pad)..(hi + pad));
            draw_probability_in(upper, c, x, &|v| linear_tick_label(*v), LINEAR_LIGHT_LINES)?;
        }
        Ok(())
    })
}

/// `c` with its x label saying how many of its values lie below `lo`, the low end of its
/// log axis (more decades below the largest than [`LOG_AXIS_MAX_DECADES`]), so that they
/// are not left out unsaid; None when none does.
fn off_axis_told(c: &ProbabilityChart, lo: f64) -> Option<ProbabilityChart> {
    let below = c.series.iter().flat_map(|(_, r)| r.iter()).filter(|r| r[0] < lo).count();
    (below > 0).then(|| ProbabilityChart {
        x_desc: format!(
            "{} ({} below {} off the axis)",
            c.x_desc,
            crate::error::counted(below as u64, "value"),
            short_number(lo)
        ),
        ..c.clone()
    })
}

/// Writes a probability chart and `name.csv` (`series,x,probability,wilson95_lo,wilson95_hi`).
pub fn probability_chart(
    dir: &Path,
    name: &str,
    c: &ProbabilityChart,
    opts: &FigureOptions,
) -> Result<Vec<PathBuf>> {
    let mut csv = String::from("series,x,probability,wilson95_lo,wilson95_hi\n");
    for (n, rows) in &c.series {
        for r in rows {
            // A category by its name.
            let x = c
                .x_labels
                .get(r[0] as usize)
                .filter(|_| r[0] >= 0.0)
                .cloned()
                .unwrap_or_else(|| r[0].to_string());
            csv += &format!("{n},{x},{},{},{}\n", r[1], r[2], r[3]);
        }
    }
    with_csv(dir, name, &csv, render!(dir, name, opts, |root| draw_probability(root, c)))
}

/// Histograms (one or more series of bars) on a linear or logarithmic x axis.
#[derive(Clone, Debug, PartialEq)]
pub struct Bars {
    /// Title.
    pub title: String,
    /// Caption.
    pub caption: String,
    /// x axis label.
    pub x_desc: String,
    /// Logarithmic x axis.
    pub log_x: bool,
    /// Series names.
    pub series: Vec<String>,
    /// Bars: (series, low edge, high edge, count).
    pub bars: Vec<(usize, f64, f64, u64)>,
}

/// The series' colours, one for each of a run's thresholds at least (more series, as a
/// sweep's, take them again in turn).
const PALETTE: [(u8, u8, u8); 8] = [
    (30, 60, 160),
    (200, 60, 40),
    (40, 150, 70),
    (150, 80, 170),
    (220, 150, 30),
    (60, 160, 180),
    (110, 110, 110),
    (230, 100, 170),
];

fn draw_bars_in<
    DB: DrawingBackend,
    X: Ranged<ValueType = f64> + plotters::coord::ranged1d::ValueFormatter<f64>,
>(
    upper: &DrawingArea<DB, Shift>,
    c: &Bars,
    x: X,
    x_label: &dyn Fn(&f64) -> String,
    x_light_lines: usize,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    // Counts on an integer axis, so that its ticks are whole numbers of paths.
    let max = c.bars.iter().map(|b| b.3).max().unwrap_or(1).max(1);
    let top = max + (max / 10).max(1);
    let mut chart =
        chart_frame(upper, &c.title, 40, 60).build_cartesian_2d(x, 0u64..top).map_err(plot_err)?;
    let mut mesh = chart.configure_mesh();
    mesh.x_desc(c.x_desc.as_str()).y_desc("paths");
    mesh.x_label_formatter(x_label).x_max_light_lines(x_light_lines);
    mesh.draw().map_err(plot_err)?;
    for (si, name) in c.series.iter().enumerate() {
        let (r, g, b) = PALETTE[si % PALETTE.len()];
        let col = RGBColor(r, g, b);
        chart
            .draw_series(
                c.bars
                    .iter()
                    .filter(|b| b.0 == si && b.3 > 0)
                    .map(|b| Rectangle::new([(b.1, 0), (b.2, b.3)], col.mix(0.45).filled())),
            )
            .map_err(plot_err)?
            .label(name.as_str())
            .legend(move |(x, y)| {
                Rectangle::new([(x, y - 5), (x + 18, y + 5)], col.mix(0.45).filled())
            });
    }
    draw_legend(&mut chart, SeriesLabelPosition::UpperRight)?;
    Ok(())
}

fn draw_bars<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, c: &Bars) -> Result<()>
where
    DB::ErrorType: 'static,
{
    framed(root, &c.caption, |upper| {
        let lo = c.bars.iter().map(|b| b.1).fold(f64::INFINITY, f64::min);
        let hi = c.bars.iter().map(|b| b.2).fold(f64::NEG_INFINITY, f64::max);
        let (lo, hi) = if lo.is_finite() && hi > lo { (lo, hi) } else { (0.0, 1.0) };
        if c.log_x {
            let lo = lo_within_log_span(lo.max(1e-300), hi);
            let label = |v: &f64| log_tick_label(*v, lo, hi);
            let x = plotters::coord::combinators::LogCoord::<f64>::from((lo..hi).log_scale());
            draw_bars_in(upper, c, x, &label, log_light_lines(lo, hi))?;
        } else {
            draw_bars_in(
                upper,
                c,
                plotters::coord::types::RangedCoordf64::from(lo..hi),
                &|v| linear_tick_label(*v),
                LINEAR_LIGHT_LINES,
            )?;
        }
        Ok(())
    })
}

/// Writes a histogram chart and `name.csv` (`series,bin_lo,bin_hi,count`).
pub fn bars_chart(dir: &Path, name: &str, c: &Bars, opts: &FigureOptions) -> Result<Vec<PathBuf>> {
    let mut csv = String::from("series,bin_lo,bin_hi,count\n");
    for b in &c.bars {
        csv += &format!("{},{},{},{}\n", c.series[b.0], b.1, b.2, b.3);
    }
    with_csv(dir, name, &csv, render!(dir, name, opts, |root| draw_bars(root, c)))
}

/// A planar formation: targets and edges, initial positions, where the deterministic run
/// settled, final positions of a few annealed paths, one path's trajectory.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FormationPicture {
    /// Target positions b_i.
    pub targets: Vec<[f64; 2]>,
    /// Edges (i, j).
    pub edges: Vec<(u32, u32)>,
    /// a(0) of the traced path.
    pub initial: Vec<[f64; 2]>,
    /// Where the deterministic (RK4) run settled, when a(0) is shared.
    pub deterministic: Option<Vec<[f64; 2]>>,
    /// Final positions of the first few paths.
    pub finals: Vec<Vec<[f64; 2]>>,
    /// The traced path's configuration at each checkpoint.
    pub trajectory: Vec<Vec<[f64; 2]>>,
}

fn draw_formation<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    f: &FormationPicture,
    title: &str,
    caption: &str,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    framed(root, caption, |upper| {
        let all = f
            .targets
            .iter()
            .chain(&f.initial)
            .chain(f.finals.iter().flatten())
            .chain(f.trajectory.iter().flatten())
            .chain(f.deterministic.iter().flatten());
        let (mut x0, mut x1, mut y0, mut y1) =
            (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        for p in all {
            x0 = x0.min(p[0]);
            x1 = x1.max(p[0]);
            y0 = y0.min(p[1]);
            y1 = y1.max(p[1]);
        }
        let pad = 0.08 * (x1 - x0).max(y1 - y0).max(1e-6);
        let mut chart = chart_frame(upper, title, 35, 45)
            .build_cartesian_2d((x0 - pad)..(x1 + pad), (y0 - pad)..(y1 + pad))
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc("x")
            .y_desc("y")
            .x_label_formatter(&|v| linear_tick_label(*v))
            .y_label_formatter(&|v| linear_tick_label(*v))
            .draw()
            .map_err(plot_err)?;
        let grey = RGBColor(150, 150, 150);
        chart
            .draw_series(f.edges.iter().map(|&(i, j)| {
                PathElement::new(
                    vec![
                        (f.targets[i as usize][0], f.targets[i as usize][1]),
                        (f.targets[j as usize][0], f.targets[j as usize][1]),
                    ],
                    grey.stroke_width(2),
                )
            }))
            .map_err(plot_err)?;
        let traj_col = RGBColor(220, 150, 30);
        for agent in 0..f.targets.len() {
            let pts: Vec<(f64, f64)> =
                f.trajectory.iter().filter_map(|c| c.get(agent)).map(|p| (p[0], p[1])).collect();
            let s = chart
                .draw_series(LineSeries::new(pts, traj_col.mix(0.7).stroke_width(1)))
                .map_err(plot_err)?;
            if agent == 0 {
                s.label("trajectory of path 0").legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], traj_col.stroke_width(2))
                });
            }
        }
        let fin = RGBColor(40, 150, 70);
        chart
            .draw_series(
                f.finals.iter().flatten().map(|p| Circle::new((p[0], p[1]), 3, fin.filled())),
            )
            .map_err(plot_err)?
            .label("final positions (annealed paths)")
            .legend(move |(x, y)| Circle::new((x + 9, y), 3, fin.filled()));
        let init = RGBColor(30, 60, 160);
        chart
            .draw_series(
                f.initial.iter().map(|p| Circle::new((p[0], p[1]), 6, init.stroke_width(2))),
            )
            .map_err(plot_err)?
            .label("initial positions a(0)")
            .legend(move |(x, y)| Circle::new((x + 9, y), 6, init.stroke_width(2)));
        if let Some(d) = &f.deterministic {
            let red = RGBColor(200, 40, 40);
            chart
                .draw_series(d.iter().map(|p| Cross::new((p[0], p[1]), 7, red.stroke_width(3))))
                .map_err(plot_err)?
                .label("deterministic run settled here")
                .legend(move |(x, y)| Cross::new((x + 9, y), 6, red.stroke_width(3)));
        }
        chart
            .draw_series(f.targets.iter().map(|p| {
                Rectangle::new(
                    [
                        (p[0] - pad * 0.12, p[1] - pad * 0.12),
                        (p[0] + pad * 0.12, p[1] + pad * 0.12),
                    ],
                    BLACK.stroke_width(2),
                )
            }))
            .map_err(plot_err)?
            .label("targets b and the graph's edges")
            .legend(|(x, y)| {
                Rectangle::new([(x + 3, y - 5), (x + 13, y + 5)], BLACK.stroke_width(2))
            });
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 13))
            .draw()
            .map_err(plot_err)?;
        Ok(())
    })
}

/// Writes the formation picture and `name.csv` (`kind,index,agent,x,y`).
pub fn formation_chart(
    dir: &Path,
    name: &str,
    f: &FormationPicture,
    title: &str,
    caption: &str,
    opts: &FigureOptions,
) -> Result<Vec<PathBuf>> {
    let mut csv = String::from("kind,index,agent,x,y\n");
    let mut rows = |kind: &str, index: usize, pts: &[[f64; 2]]| {
        for (a, p) in pts.iter().enumerate() {
            csv += &format!("{kind},{index},{a},{},{}\n", p[0], p[1]);
        }
    };
    rows("target", 0, &f.targets);
    rows("initial", 0, &f.initial);
    if let Some(d) = &f.deterministic {
        rows("deterministic", 0, d);
    }
    for (k, c) in f.finals.iter().enumerate() {
        rows("final", k, c);
    }
    for (k, c) in f.trajectory.iter().enumerate() {
        rows("trajectory", k, c);
    }
    with_csv(
        dir,
        name,
        &csv,
        render!(dir, name, opts, |root| draw_formation(root, f, title, caption)),
    )
}

/// A probability over a grid of two parameters, one coloured cell per grid cell.
#[derive(Clone, Debug, PartialEq)]
pub struct Heatmap {
    /// Title.
    pub title: String,
    /// Caption.
    pub caption: String,
    /// x axis label.
    pub x_desc: String,
    /// y axis label.
    pub y_desc: String,
    /// The x values (columns).
    pub xs: Vec<f64>,
    /// The y values (rows).
    pub ys: Vec<f64>,
    /// `cells[row][column]` = [probability, low, high].
    pub cells: Vec<Vec<[f64; 3]>>,
}

fn heat_color(p: f64) -> RGBColor {
    // White (0) to deep blue (1).
    let t = if p.is_finite() { p.clamp(0.0, 1.0) } else { 0.0 };
    let lerp = |a: f64, b: f64| (a + (b - a) * t).round() as u8;
    RGBColor(lerp(255.0, 20.0), lerp(255.0, 60.0), lerp(255.0, 160.0))
}

fn draw_heatmap<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, c: &Heatmap) -> Result<()>
where
    DB::ErrorType: 'static,
{
    framed(root, &c.caption, |upper| {
        let (nx, ny) = (c.xs.len(), c.ys.len());
        let xs = distinct_labels(&c.xs);
        let ys = distinct_labels(&c.ys);
        let mut chart = chart_frame(upper, &c.title, 40, 70)
            .build_cartesian_2d(0f64..nx as f64, 0f64..ny as f64)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc(c.x_desc.as_str())
            .y_desc(c.y_desc.as_str())
            .x_labels(nx * 2 + 1)
            .y_labels(ny * 2 + 1)
            .x_label_formatter(&|v| slot_label(*v, 0.5, &xs))
            .y_label_formatter(&|v| slot_label(*v, 0.5, &ys))
            .draw()
            .map_err(plot_err)?;
        for (yi, row) in c.cells.iter().enumerate() {
            for (xi, cell) in row.iter().enumerate() {
                let (x, y) = (xi as f64, yi as f64);
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(x, y), (x + 1.0, y + 1.0)],
                        heat_color(cell[0]).filled(),
                    )))
                    .map_err(plot_err)?;
                let ink = if cell[0] > 0.55 { WHITE } else { BLACK };
                chart
                    .draw_series(std::iter::once(Text::new(
                        format!("{:.2}", cell[0]),
                        (x + 0.38, y + 0.55),
                        ("sans-serif", 14).into_font().color(&ink),
                    )))
                    .map_err(plot_err)?;
            }
        }
        Ok(())
    })
}

/// Writes a heatmap and `name.csv` (`x,y,probability,wilson95_lo,wilson95_hi`).
pub fn heatmap_chart(
    dir: &Path,
    name: &str,
    c: &Heatmap,
    opts: &FigureOptions,
) -> Result<Vec<PathBuf>> {
    let mut csv = String::from("x,y,probability,wilson95_lo,wilson95_hi\n");
    for (yi, row) in c.cells.iter().enumerate() {
        for (xi, cell) in row.iter().enumerate() {
            csv += &format!(
                "{},{},{},{},{}\n",
                c.xs[xi],
                c.ys[yi],
                num(cell[0]),
                num(cell[1]),
                num(cell[2])
            );
        }
    }
    with_csv(dir, name, &csv, render!(dir, name, opts, |root| draw_heatmap(root, c)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run's figures tell every threshold apart: as many distinct colours as ε may have.
    #[test]
    fn every_threshold_has_its_own_colour() {
        assert!(PALETTE.len() >= crate::scenario::MAX_THRESHOLDS);
        for (k, c) in PALETTE.iter().enumerate() {
            assert!(!PALETTE[..k].contains(c), "colour {k} repeats");
        }
    }

    #[test]
    fn a_figure_that_cannot_be_put_in_place_leaves_no_temporary_and_names_its_file() {
        let tmp = tempfile::tempdir().unwrap();
        let bars = Bars {
            title: "t".into(),
            caption: "c".into(),
            x_desc: "x".into(),
            log_x: false,
            series: vec!["s".into()],
            bars: vec![(0, 0.0, 1.0, 3), (0, 1.0, 2.0, 5)],
        };
        // A directory where the SVG goes: its rename fails after the drawing.
        std::fs::create_dir(tmp.path().join("b.svg")).unwrap();
        let e = bars_chart(tmp.path(), "b", &bars, &FigureOptions::default()).unwrap_err();
        assert!(e.to_string().contains("b.svg"), "{e}");
        let mut left: Vec<String> = std::fs::read_dir(tmp.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        assert_eq!(left, ["b.png", "b.svg"], "the PNG drawn before, no temporary");
        // Drawing into a directory that is gone fails naming the figure's file.
        let gone = tmp.path().join("gone");
        let e = bars_chart(&gone, "b", &bars, &FigureOptions::default()).unwrap_err();
        assert!(e.to_string().contains("cannot draw") && e.to_string().contains("b.png"), "{e}");
    }

    /// The grid lines plotters draws on a log axis from `lo` to `hi` with the limit
    /// [`log_light_lines`] chooses (its light points include the bold ones), as distinct
    /// values counted per decade (`floor(log10)` of each, rounded against binary noise).
    fn grid_lines_per_decade(lo: f64, hi: f64) -> std::collections::BTreeMap<i32, usize> {
        use plotters::coord::ranged1d::{LightPoints, Ranged};
        let axis = plotters::coord::combinators::LogCoord::<f64>::from((lo..hi).log_scale());
        let mut points: Vec<f64> =
            axis.key_points(LightPoints::new(MESH_LABELS, MESH_LABELS * log_light_lines(lo, hi)));
        points.sort_by(f64::total_cmp);
        points.dedup_by(|a, b| (*a / *b - 1.0).abs() < 1e-9);
        let mut per = std::collections::BTreeMap::new();
        for v in points {
            *per.entry((v.log10() + 1e-9).floor() as i32).or_insert(0) += 1;
        }
        per
    }

    #[test]
    fn a_log_axis_over_more_decades_than_f64_spans_is_drawn_and_says_what_it_leaves_off() {
        // 1e-320..1 made plotters' tick count hi/lo overflow and its loop run for ever: a
        // sweep of c1 over 1e-320..1:log:3 never finished drawing its plot.
        for (lo, hi) in
            [(1e-320, 1.0), (f64::MIN_POSITIVE, f64::MAX / 10.0), (1e-300, 1e300), (1e-3, 1.0)]
        {
            let r = log_range([lo, hi].into_iter());
            assert!(
                (r.end / r.start).is_finite()
                    && (r.end / r.start).log10() <= LOG_AXIS_MAX_DECADES as f64 + 1e-6,
                "{lo}..{hi}: {r:?}"
            );
            assert!(r.start.is_normal() && r.end >= hi, "{lo}..{hi}: {r:?}");
        }
        assert_eq!(
            log_range([1e-3, 1.0].into_iter()).start,
            1e-3 * (1.0 - 1e-9),
            "a span within the limit keeps its low end"
        );
        let rows = vec![[1e-320, 0.0, 0.0, 0.1], [1e-160, 0.2, 0.1, 0.3], [1.0, 0.4, 0.3, 0.5]];
        let chart = ProbabilityChart {
            title: "t".into(),
            caption: "c".into(),
            x_desc: "c1".into(),
            y_desc: "p".into(),
            log_x: true,
            series: vec![("ε = 0.1".into(), rows)],
            x_labels: vec![],
        };
        let lo = log_range(chart.series[0].1.iter().map(|r| r[0])).start / 2.0;
        assert_eq!(
            off_axis_told(&chart, lo).unwrap().x_desc,
            format!("c1 (1 value below {} off the axis)", short_number(lo))
        );
        assert_eq!(off_axis_told(&chart, 1e-400), None);
        // Drawn in a thread, so that a regression fails here instead of hanging the tests.
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().to_path_buf();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            tx.send(
                probability_chart(&dir, "p", &chart, &FigureOptions::default()).map(|f| f.len()),
            )
        });
        let drawn = rx
            .recv_timeout(std::time::Duration::from_secs(120))
            .expect("the chart is drawn within 2 minutes");
        assert!(drawn.unwrap() >= 1 && tmp.path().join("p.png").exists());
    }

    #[test]
    fn a_log_axis_is_labelled_at_both_of_its_decades() {
        // The Φ chart's axis runs from the decade below its lowest value to the one above
        // its highest; plotters finds its first tick as 10^ceil(ln lo / ln 10), which for
        // lo = 1e-3 is 1e-2 (the quotient is −2.9999999999999996): the circle's figure at
        // dt = 0.05 had no label at its bottom edge. (Below 2.2e-16 plotters draws no
        // ticks at all.)
        use plotters::coord::ranged1d::{BoldPoints, Ranged};
        let mut missed = Vec::new();
        for low in -15..20 {
            for span in 1..6 {
                let values = [2.0 * 10f64.powi(low), 0.5 * 10f64.powi(low + span)];
                let r = log_range(values.into_iter());
                let axis =
                    plotters::coord::combinators::LogCoord::<f64>::from(r.clone().log_scale());
                let ticks: Vec<f64> = axis.key_points(BoldPoints(MESH_LABELS));
                let has = |v: f64| ticks.iter().any(|t| (t / v - 1.0).abs() < 1e-9);
                if !(has(10f64.powi(low)) && has(10f64.powi(low + span))) {
                    missed.push((low, span, ticks));
                }
                assert!(r.start <= values[0] && values[1] <= r.end, "{r:?} holds {values:?}");
                let near = |a: f64, b: f64| (a / b - 1.0).abs() < 1e-8;
                assert!(
                    near(r.start, 10f64.powi(low)) && near(r.end, 10f64.powi(low + span)),
                    "{r:?}"
                );
            }
        }
        assert!(missed.is_empty(), "decades without a tick at an end: {missed:?}");
    }

    #[test]
    fn a_log_axis_has_at_most_the_nine_light_lines_of_a_decade() {
        // Φ(T) of the star at T = 200 spans 0.045 .. 3.3: with plotters' default limit
        // each of its decades got 99 evenly spaced lines (the bold one and 99 light).
        for (lo, hi) in
            [(0.045, 3.3), (0.5, 0.9), (1e-3, 1.0), (0.02, 2.0), (1e-16, 1e38), (3e-7, 4e-6)]
        {
            let per = grid_lines_per_decade(lo, hi);
            assert!(per.values().all(|&n| n <= 9), "{lo}..{hi}: {per:?}");
            // A decade the axis holds whole still gets its light lines: 1, 2, …, 9 × 10^k.
            if hi / lo >= 100.0 && hi / lo < 1e10 {
                assert!(per.values().any(|&n| n == 9), "{lo}..{hi}: {per:?}");
            }
        }
        let per = grid_lines_per_decade(0.045, 3.3);
        assert_eq!(per, [(-1, 9), (0, 3)].into(), "0.1, 0.2, …, 0.9, then 1, 2, 3");
    }

    #[test]
    fn tick_numbers_are_short_and_free_of_binary_noise() {
        assert_eq!(short_number(0.30000000000000004), "0.3");
        assert_eq!(short_number(0.7000000000000001), "0.7");
        assert_eq!(short_number(1.0), "1");
        assert_eq!(short_number(50.0), "50");
        assert_eq!(short_number(2500.0), "2500");
        assert_eq!(short_number(0.001), "0.001");
        assert_eq!(short_number(0.0025), "0.0025");
        assert_eq!(short_number(1.5e-5), "1.5e-5");
        assert_eq!(short_number(1e-7), "1e-7");
        assert_eq!(short_number(2e4), "2e4");
        assert_eq!(short_number(0.0), "0");
        assert_eq!(number_in_digits(0.0031622776601683794, 4), "0.003162");
        assert_eq!(linear_tick_label(5000.0), "5000");
        assert_eq!(linear_tick_label(0.30000000000000004), "0.3");
        assert_eq!(linear_tick_label(-2.5), "-2.5");
        assert_eq!(linear_tick_label(-0.0), "0");
        assert_eq!(linear_tick_label(0.005), "0.005");
        assert_eq!(linear_tick_label(2e-8), "2e-8");
        assert_eq!(number_in_digits(31622.776601683792, 2), "3.2e4");
    }

    #[test]
    fn grid_labels_are_short_but_tell_the_values_apart() {
        let log7: Vec<f64> = (0..7).map(|k| 10f64.powf(-4.0 + 0.5 * k as f64)).collect();
        assert_eq!(
            distinct_labels(&log7),
            ["1e-4", "3.16e-4", "0.001", "0.00316", "0.01", "0.0316", "0.1"]
        );
        // Three and four digits would print 0.001 twice.
        assert_eq!(distinct_labels(&[0.001, 0.0010004, 0.002]), ["0.001", "0.0010004", "0.002"]);
        // A repeated value is not a reason for more digits.
        assert_eq!(distinct_labels(&[0.5, 0.5, 1.0 / 3.0]), ["0.5", "0.5", "0.333"]);
    }

    #[test]
    fn a_log_axis_labels_one_two_five_where_it_has_two_of_them() {
        // 0.02 ..= 2 holds 0.02, 0.05, 0.1, 0.2, 0.5, 1, 2: the digits between are bare.
        let l = |v: f64| log_tick_label(v, 0.02, 2.0);
        assert_eq!(l(0.1), "0.1");
        assert_eq!(l(0.2), "0.2");
        assert_eq!(l(0.5), "0.5");
        assert_eq!(l(1.0000000000000002), "1");
        assert_eq!(l(0.30000000000000004), "");
        assert_eq!(l(0.7000000000000001), "");
        assert_eq!(l(0.9), "");
        // Within 0.3 ..= 0.45 there is no 1-2-5 tick at all: every tick is labelled.
        assert_eq!(log_tick_label(0.4, 0.3, 0.45), "0.4");
        // One 1-2-5 tick (0.5 in 0.45 ..= 0.9) is not enough either.
        assert_eq!(log_tick_label(0.7000000000000001, 0.45, 0.9), "0.7");
        assert!(
            is_one_two_five(5e-9)
                && is_one_two_five(100.0)
                && !is_one_two_five(3.0)
                && !is_one_two_five(0.0)
        );
    }
}
