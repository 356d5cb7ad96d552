//! Figures: produced for every result, decodable at the requested size, with text drawn
//! from the embedded font (no system font is ever looked up), and the CSV beside each
//! equal to the run's own numbers.

mod common;
#[allow(unused_imports)]
use common::*;

use std::path::Path;
use std::process::{Command, Output};

/// Runs `ensemble` with a fontconfig that knows no fonts at all, as on a bare machine: the
/// text of the PNGs must come from the embedded font.
fn ensemble(args: &[&str]) -> Output {
    let fonts = tmpdir("fonts");
    let conf = fonts.join("fonts.conf");
    std::fs::write(&conf, "<?xml version=\"1.0\"?>\n<fontconfig></fontconfig>\n").unwrap();
    ensemble_with_env(
        args,
        &[("FONTCONFIG_FILE", conf.as_os_str()), ("XDG_DATA_HOME", "/nonexistent".as_ref())],
    )
}

#[test]
fn the_binary_does_not_use_fontconfig() {
    // Where ldd exists, the binary must not link libfontconfig or libfreetype.
    if let Ok(o) = Command::new("ldd").arg(env!("CARGO_BIN_EXE_ensemble")).output() {
        let libs = String::from_utf8_lossy(&o.stdout);
        assert!(!libs.contains("fontconfig") && !libs.contains("freetype"), "{libs}");
    }
}

/// Decodes a PNG, checks its size, and returns the share of non-white pixels in its top
/// 40 rows (where the title is drawn).
fn png_title_ink(path: &Path, w: u32, h: u32) -> f64 {
    let img = image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).to_rgb8();
    assert_eq!((img.width(), img.height()), (w, h), "{}", path.display());
    let mut ink = 0;
    for y in 0..40 {
        for x in 0..w {
            let p = img.get_pixel(x, y);
            if p[0] < 128 && p[1] < 128 && p[2] < 128 {
                ink += 1;
            }
        }
    }
    ink as f64 / (40 * w) as f64
}

fn csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    let header = lines.next().unwrap().split(',').map(String::from).collect();
    (header, lines.map(|l| l.split(',').map(String::from).collect()).collect())
}

fn column(data: &(Vec<String>, Vec<Vec<String>>), name: &str) -> Vec<f64> {
    let i = data
        .0
        .iter()
        .position(|h| h == name)
        .unwrap_or_else(|| panic!("no column {name} in {:?}", data.0));
    data.1.iter().map(|r| r[i].parse().unwrap_or(f64::NAN)).collect()
}

/// The texts of an SVG's `<text>` elements, with whether each is right-aligned (the y
/// axis's tick labels are).
fn svg_texts(svg: &str) -> Vec<(bool, String)> {
    svg.split("<text")
        .skip(1)
        .filter_map(|t| {
            let (attrs, rest) = t.split_once('>')?;
            let body = rest.split("</text>").next()?.trim();
            Some((attrs.contains("text-anchor=\"end\""), body.to_string()))
        })
        .collect()
}

#[test]
fn every_result_is_a_picture_with_its_numbers_beside_it() {
    let dir = tmpdir("run");
    let d = dir.display().to_string();
    let o = ensemble(&[
        "--paths",
        "120",
        "--graph",
        "star",
        "--dt",
        "0.05",
        "--t-end",
        "400",
        "--checkpoints",
        "40",
        "--eps",
        "0.5,0.2,0.1",
        "--backend",
        "cpu",
        "--quiet",
        "--out",
        &d,
        "--plot",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Redraw at another size with `ensemble plot`.
    let o = ensemble(&["plot", &d, "--width", "640", "--height", "400"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for name in ["phi_band", "convergence", "hit_times", "final_phi", "formation"] {
        let ink = png_title_ink(&dir.join(format!("{name}.png")), 640, 400);
        assert!(ink > 0.002, "{name}.png has no title text ({ink})");
        let svg = std::fs::read_to_string(dir.join(format!("{name}.svg"))).unwrap();
        assert!(svg.starts_with("<svg") && svg.contains("width=\"640\""), "{name}.svg");
        assert!(dir.join(format!("{name}.csv")).exists());
        // Tick labels are short numbers, never binary noise like 0.30000000000000004, and
        // a histogram counts whole paths.
        let texts = svg_texts(&svg);
        assert!(texts.len() > 5, "{name}.svg: {texts:?}");
        for (right, t) in &texts {
            if t.parse::<f64>().is_ok() {
                assert!(t.len() <= 7, "{name}.svg: tick label {t}");
            }
            if *right && ["hit_times", "final_phi"].contains(&name) {
                assert!(t.parse::<u64>().is_ok(), "{name}.svg: count label {t}");
            }
        }
    }
    // The band's CSV is the run's timeseries.
    let band = csv(&dir.join("phi_band.csv"));
    let ts = csv(&dir.join("timeseries.csv"));
    for q in ["t", "q05", "q25", "q50", "q75", "q95"] {
        let (a, b) = (column(&band, q), column(&ts, q));
        assert_eq!(a.len(), b.len());
        assert!(
            a.iter()
                .zip(&b)
                .all(|(x, y)| (x.is_nan() && y.is_nan()) || (x - y).abs() <= 1e-12 * y.abs()),
            "{q} differs"
        );
    }
    // The convergence CSV is summary.json's.
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    let conv = csv(&dir.join("convergence.csv"));
    for (k, p) in column(&conv, "probability").iter().enumerate() {
        assert_eq!(*p, json["convergence"][k]["probability"].as_f64().unwrap());
        assert_eq!(
            column(&conv, "wilson95_lo")[k],
            json["convergence"][k]["wilson95"][0].as_f64().unwrap()
        );
    }
    // The final-Φ histogram counts every path that did not fail, the hitting-time one
    // every path that got below each ε.
    let fin = csv(&dir.join("final_phi.csv"));
    let ok =
        json["run"]["paths_completed"].as_u64().unwrap() - json["run"]["failed"].as_u64().unwrap();
    assert_eq!(column(&fin, "count").iter().sum::<f64>() as u64, ok);
    let hits = csv(&dir.join("hit_times.csv"));
    let per_eps: f64 =
        hits.1.iter().filter(|r| r[0] == "ε = 0.5").map(|r| r[3].parse::<f64>().unwrap()).sum();
    assert_eq!(per_eps as u64, json["convergence"][0]["ever_reached"].as_u64().unwrap());
    // The formation CSV has the five targets, a(0), the deterministic run and a trajectory.
    let f = std::fs::read_to_string(dir.join("formation.csv")).unwrap();
    for kind in ["target,", "initial,", "deterministic,", "final,", "trajectory,"] {
        assert!(f.contains(kind), "formation.csv lacks {kind}");
    }
    assert!(f.contains("target,0,4,-1,-1"), "the paper's fifth target");
}

#[test]
fn run_plot_takes_the_figure_options_and_refuses_them_without_plot() {
    let dir = tmp_absent("run-plot-svg");
    let d = dir.display().to_string();
    let run = [
        "--paths",
        "40",
        "--graph",
        "star",
        "--dt",
        "0.05",
        "--t-end",
        "50",
        "--backend",
        "cpu",
        "--quiet",
        "--out",
        &d,
    ];
    // Without --plot the options would do nothing: refused before the run writes anything.
    let mut args = run.to_vec();
    args.extend(["--format", "svg"]);
    let o = ensemble(&args);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--format/--width/--height") && err.contains("given without --plot"),
        "{err}"
    );
    assert!(!dir.exists(), "a refused run wrote {d}");
    // A bad size is refused before the run, not after it.
    let mut args = run.to_vec();
    args.extend(["--plot", "--width", "50"]);
    let o = ensemble(&args);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("100 ..= 8000 pixels"));
    assert!(!dir.exists());
    let mut args = run.to_vec();
    args.extend(["--plot", "--format", "svg", "--width", "640", "--height", "400"]);
    let o = ensemble(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for name in ["phi_band", "convergence", "hit_times", "final_phi", "formation"] {
        let svg = std::fs::read_to_string(dir.join(format!("{name}.svg"))).unwrap();
        assert!(svg.contains("width=\"640\"") && svg.contains("height=\"400\""), "{name}.svg");
        assert!(!dir.join(format!("{name}.png")).exists(), "{name}.png drawn with --format svg");
    }
    let manifest = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
    assert!(manifest.contains("phi_band.svg") && !manifest.contains(".png"), "{manifest}");
}

/// `ensemble plot DIR` that cannot draw one figure (its file blocked, as a full disk would)
/// fails naming it, and lists the figures it drew before in the manifest, so that the next
/// run in DIR removes them with the rest of this run.
#[test]
fn figures_drawn_before_one_that_fails_belong_to_the_run() {
    let dir = tmp_absent("plot-fails");
    let d = dir.display().to_string();
    let run = [
        "--paths",
        "40",
        "--graph",
        "star",
        "--dt",
        "0.05",
        "--t-end",
        "50",
        "--backend",
        "cpu",
        "--quiet",
        "--out",
        &d,
    ];
    let o = ensemble(&run);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::create_dir(dir.join("final_phi.svg")).unwrap();
    let o = ensemble(&["plot", &d]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("final_phi.svg"), "{err}");
    let manifest = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
    for f in ["phi_band.png", "phi_band.csv", "hit_times.svg", "final_phi.png"] {
        assert!(
            dir.join(f).is_file() && manifest.contains(&format!("\"{f}\"")),
            "{f} not listed: {manifest}"
        );
    }
    assert!(
        !manifest.contains("final_phi.svg") && !dir.join("formation.png").exists(),
        "{manifest}"
    );
    std::fs::remove_dir(dir.join("final_phi.svg")).unwrap();
    // The next run (another scenario, no figures, asked to replace it) leaves none of them.
    let o = ensemble(&[&run[..], &["--c2", "0.002", "--overwrite"]].concat());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in ["phi_band.png", "phi_band.csv", "hit_times.svg", "final_phi.png"] {
        assert!(!dir.join(f).exists(), "{f} of the earlier run left beside the new one");
    }
}

#[test]
fn paper_figure_comes_out_of_one_command() {
    let dir = tmpdir("paper");
    let d = dir.display().to_string();
    let o = ensemble(&[
        "figure",
        "paper-star",
        "--paths",
        "64",
        "--dt",
        "0.05",
        "--backend",
        "cpu",
        "--out",
        &d,
        "--width",
        "800",
        "--height",
        "500",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(png_title_ink(&dir.join("paper-star.png"), 800, 500) > 0.002);
    assert!(std::fs::read_to_string(dir.join("paper-star.svg")).unwrap().contains("Figure 1"));
    let data = csv(&dir.join("paper-star.csv"));
    assert_eq!(
        data.0,
        ["t", "q05", "q25", "q50", "q75", "q95", "deterministic_rk4", "one_annealed_path"]
    );
    let det = column(&data, "deterministic_rk4");
    let path = column(&data, "one_annealed_path");
    assert_eq!(det[0], 32.0, "Φ of INIT1");
    // The smooth curve levels off above zero; the annealed path falls well below it.
    assert!(*det.last().unwrap() > 0.5);
    assert!(*path.last().unwrap() < 0.1 * det.last().unwrap());
}

/// A figure stopped by a signal (before or after its first batch) says it was not drawn
/// and leaves no figure file.
#[test]
#[cfg(unix)]
fn a_stopped_figure_says_it_was_not_drawn() {
    let dir = tmp_absent("paper-stopped");
    let d = dir.display().to_string();
    let args = ["figure", "paper-circle", "--paths", "3000", "--backend", "cpu", "--out", &d];
    let o = ensemble_signalled_when(&args, libc::SIGINT, |_| dir.exists());
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{out}{err}");
    assert!(err.contains("error: interrupted: the figure was not drawn"), "{err}");
    assert!(!dir.exists(), "a figure file was written, or the directory made for it left");
}

#[test]
fn missing_or_malformed_run_directories_fail_clearly() {
    let o = ensemble(&["plot", "/no/such/run/dir"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("/no/such/run/dir") && err.contains("not a directory"), "{err}");
    let dir = tmpdir("bad");
    std::fs::write(dir.join("summary.json"), "{ \"schema\": 3 ").unwrap();
    let o = ensemble(&["plot", &dir.display().to_string()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("summary.json: line 1: not of the format this version writes (invalid type: integer `3`"), "{err}");
    for (text, says) in [
        (
            "{ \"schema\": \"formation",
            "summary.json: line 1: the file ends early, cut off or half-written",
        ),
        ("not json", "summary.json: line 1: not valid JSON (expected ident, column 2)"),
    ] {
        std::fs::write(dir.join("summary.json"), text).unwrap();
        let o = ensemble(&["plot", &dir.display().to_string()]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains(says), "{err}");
    }
    // A shard's directory says to plot the merge.
    let shard = tmp_absent("a-shard");
    let s = shard.display().to_string();
    ensemble_ok(&[
        "--paths",
        "20",
        "--t-end",
        "5",
        "--dt",
        "0.05",
        "--backend",
        "cpu",
        "--quiet",
        "--shard",
        "0/2",
        "--out",
        &s,
    ]);
    let o = ensemble(&["plot", &s]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("one shard of an ensemble") && err.contains("ensemble merge"), "{err}");
    let o = ensemble(&["figure", "paper-triangle"]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn figure_takes_the_scheme() {
    let path_of = |scheme: &str| {
        let dir = tmpdir(&format!("figure-{scheme}"));
        let d = dir.display().to_string();
        ensemble_ok(&[
            "figure",
            "paper-circle",
            "--paths",
            "16",
            "--dt",
            "0.05",
            "--scheme",
            scheme,
            "--backend",
            "cpu",
            "--format",
            "svg",
            "--out",
            &d,
        ]);
        column(&csv(&dir.join("paper-circle.csv")), "one_annealed_path")
    };
    let (em, lm) = (path_of("em"), path_of("lm"));
    assert_eq!(em[0], lm[0], "same start");
    assert_ne!(em, lm, "the annealed path ignored --scheme");
}
