//! Sweeps: grid parsing, resumption that gives the same file as an uninterrupted sweep,
//! the CSV's columns, and a case whose answer is certain.

mod common;
#[allow(unused_imports)]
use common::*;

use std::path::Path;

/// sweep.csv without its wall-time column.
fn rows_without_wall(dir: &std::path::Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("sweep.csv")).unwrap();
    text.lines().map(|l| l.rsplit_once(',').unwrap().0.to_string()).collect()
}

/// Two cells of 3000 circle paths in batches of 64 with their rows: long enough for a
/// signal to stop the second midway.
const TWO_CELLS: [&str; 12] = [
    "sweep",
    "--c2",
    "0.001,0.002",
    "--paths",
    "3000",
    "--batch",
    "64",
    "--t-end",
    "200",
    "--backend",
    "cpu",
    "--save-paths",
];

/// `args` (two cells) resumed in `cut`, whose first cell finished, against the same sweep
/// run whole in `whole`: the cells' rows and paths files alike, no kept paths left.
fn resumes_to_the_whole_sweep(args: &[&str], cut: &Path, whole: &Path) {
    let (c, w) = (cut.display().to_string(), whole.display().to_string());
    let (out, _) = ensemble_ok(&[args, &["--quiet", "--out", &c, "--resume"]].concat());
    assert!(out.contains("1 run now, 1 already done"), "{out}");
    ensemble_ok(&[args, &["--quiet", "--out", &w]].concat());
    assert_eq!(rows_without_wall(cut), rows_without_wall(whole));
    for f in ["paths-cell-0.csv", "paths-cell-1.csv"] {
        assert!(
            std::fs::read(cut.join(f)).unwrap() == std::fs::read(whole.join(f)).unwrap(),
            "{f} differs"
        );
    }
    assert!(
        !cut.join("cell-1.partial.json").exists() && !cut.join("paths-cell-1.partial.csv").exists()
    );
}

const GRID: [&str; 14] = [
    "sweep",
    "--preset",
    "paper-star",
    "--graph",
    "star,circle",
    "--c2",
    "1e-2..1e-1:log:3",
    "--horizon-c2",
    "4",
    "--dt",
    "0.05",
    "--paths",
    "48",
    "--quiet",
];

#[test]
fn resumed_sweep_equals_an_uninterrupted_one() {
    let (a, b) = (tmp_absent("a"), tmp_absent("b"));
    let run = |dir: &Path, extra: &[&str]| {
        let mut args: Vec<&str> = GRID.to_vec();
        let d = dir.display().to_string();
        args.extend(["--backend", "cpu", "--out", &d]);
        args.extend(extra);
        let o = ensemble(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8(o.stdout).unwrap()
    };
    let out = run(&a, &[]);
    assert!(out.contains("6 cells, 6 run now"), "{out}");
    let out = run(&b, &["--max-cells", "2"]);
    assert!(out.contains("2 run now") && out.contains("stopped early"), "{out}");
    assert_eq!(rows_without_wall(&b).len(), 1 + 2 * 3, "two cells of three ε each");
    let out = run(&b, &["--resume"]);
    assert!(out.contains("4 run now, 2 already done"), "{out}");
    assert_eq!(rows_without_wall(&a), rows_without_wall(&b));
    // Each row names the arithmetic that computed it.
    let backend_col =
        formation_ensemble::sweep::SWEEP_COLUMNS.split(',').position(|c| c == "backend").unwrap();
    for row in rows_without_wall(&a).iter().skip(1) {
        assert_eq!(row.split(',').nth(backend_col), Some("cpu f32"), "{row}");
    }
    // A sweep.csv written before the unstable_step column (and before the backend column
    // too) resumes: its rows keep those fields empty.
    let columns: Vec<&str> = formation_ensemble::sweep::SWEEP_COLUMNS.split(',').collect();
    for (name, dropped) in
        [("c", &["unstable_step"][..]), ("c-older", &["unstable_step", "backend"])]
    {
        let c = tmp_absent(name);
        std::fs::create_dir_all(&c).unwrap();
        std::fs::copy(a.join("sweep.json"), c.join("sweep.json")).unwrap();
        let drop = |l: &str| {
            let kept: Vec<&str> = l
                .split(',')
                .zip(&columns)
                .filter(|(_, c)| !dropped.contains(c))
                .map(|(f, _)| f)
                .collect();
            kept.join(",")
        };
        let old: Vec<String> = std::fs::read_to_string(a.join("sweep.csv"))
            .unwrap()
            .lines()
            .take(1 + 2 * 3)
            .map(drop)
            .collect();
        std::fs::write(c.join("sweep.csv"), old.join("\n") + "\n").unwrap();
        let out = run(&c, &["--resume"]);
        assert!(out.contains("4 run now, 2 already done"), "{name}: {out}");
        let (ra, rc) = (rows_without_wall(&a), rows_without_wall(&c));
        assert_eq!(ra.len(), rc.len());
        for (k, (x, y)) in ra.iter().zip(&rc).enumerate() {
            if (1..=6).contains(&k) {
                assert_eq!(drop(x), drop(y));
                for d in dropped {
                    let col = columns.iter().position(|c| c == d).unwrap();
                    assert_eq!(y.split(',').nth(col), Some(""), "{name}: {y}");
                }
            } else {
                assert_eq!(x, y);
            }
        }
    }
    // This grid's steps are short enough for its targets.
    let unstable_col = columns.iter().position(|c| *c == "unstable_step").unwrap();
    assert!(rows_without_wall(&a)
        .iter()
        .skip(1)
        .all(|r| r.split(',').nth(unstable_col) == Some("false")));
    // The columns, and the plot with its numbers.
    let header =
        std::fs::read_to_string(a.join("sweep.csv")).unwrap().lines().next().unwrap().to_string();
    assert_eq!(header, formation_ensemble::sweep::SWEEP_COLUMNS);
    for f in ["sweep_plot.png", "sweep_plot.svg", "sweep_plot.csv"] {
        assert!(a.join(f).exists(), "{f}");
    }
    // Without --resume an existing sweep is not overwritten.
    let mut args: Vec<&str> = GRID.to_vec();
    let d = a.display().to_string();
    args.extend(["--backend", "cpu", "--out", &d]);
    let o = ensemble(&args);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--resume"));
}

/// A sweep resumed on a backend of other arithmetic keeps both kinds of rows, each
/// named in its backend column, and says so.
#[test]
fn a_sweep_resumed_on_another_backend_says_so() {
    let dir = tmp_absent("mixed");
    let d = dir.display().to_string();
    let run = |extra: &[&str]| {
        let mut args: Vec<&str> = GRID.iter().copied().filter(|a| *a != "--quiet").collect();
        args.extend(["--backend", "cpu", "--out", &d]);
        args.extend(extra);
        ensemble_ok(&args)
    };
    let (_, err) = run(&["--max-cells", "2"]);
    assert!(!err.contains("different arithmetic"), "{err}");
    let (_, err) = run(&["--resume", "--precision", "f64"]);
    assert!(err.contains("different arithmetic (cpu f32, cpu f64;"), "{err}");
    let col =
        formation_ensemble::sweep::SWEEP_COLUMNS.split(',').position(|c| c == "backend").unwrap();
    let text = std::fs::read_to_string(dir.join("sweep.csv")).unwrap();
    let backends: Vec<&str> =
        text.lines().skip(1).map(|l| l.split(',').nth(col).unwrap()).collect();
    assert_eq!(backends, [vec!["cpu f32"; 6], vec!["cpu f64"; 12]].concat());
}

#[test]
fn the_deterministic_schedule_never_converges_from_init1_on_the_star() {
    let dir = tmp_absent("none");
    let d = dir.display().to_string();
    let o = ensemble(&[
        "sweep",
        "--preset",
        "paper-star",
        "--schedule",
        "none,exp",
        "--dt",
        "0.05",
        "--t-end",
        "2000",
        "--paths",
        "64",
        "--eps",
        "0.5,0.1",
        "--backend",
        "cpu",
        "--quiet",
        "--out",
        &d,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(dir.join("sweep.csv")).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let col = |n: &str| header.iter().position(|h| *h == n).unwrap();
    let (sched, prob) = (col("schedule"), col("probability"));
    let mut seen = (0, 0);
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let p: f64 = f[prob].parse().unwrap();
        if f[sched] == "none" {
            assert_eq!(p, 0.0, "the noise-free system reached Φ < ε: {line}");
            seen.0 += 1;
        } else {
            seen.1 += 1;
            if f[col("eps")] == "0.5" {
                assert!(p > 0.9, "annealing fails where it should not: {line}");
            }
        }
    }
    assert_eq!(seen, (2, 2));
}

#[test]
fn bad_grids_are_refused_before_anything_runs() {
    for (flag, value, needle) in [
        ("--c2", "1e-4..1e-1:log:1", "--c2"),
        ("--c1", "0.5,x", "--c1"),
        ("--graph", "star,ring", "--graph"),
        ("--dt", "0..1:lin:3", "--dt"),
        ("--agents", "2.5", "--agents"),
        ("--scheme", "em,rk4", "--scheme"),
        ("--scheme", "em..lm:3", "--scheme"),
        ("--c2", "0.01,0.02,0.01", "0.01 is given twice"),
        ("--graph", "star,circle,star", "star is given twice"),
        ("--max-cells", "0", "invalid --max-cells: 0"),
    ] {
        let dir = tmp_absent("bad");
        let d = dir.display().to_string();
        let o = ensemble(&[
            "sweep",
            "--preset",
            "paper-star",
            flag,
            value,
            "--paths",
            "8",
            "--quiet",
            "--backend",
            "cpu",
            "--out",
            &d,
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{flag} {value}: {err}");
        assert!(err.contains(needle), "{flag} {value}: {err}");
        assert!(!dir.join("sweep.csv").exists());
    }
}

#[test]
fn plot_redraws_a_sweep_finished_or_not_at_any_of_its_thresholds() {
    let dir = tmp_absent("plot-sweep");
    let d = dir.display().to_string();
    let sweep = |extra: &[&str]| {
        let mut args = vec![
            "sweep",
            "--preset",
            "paper-star",
            "--c2",
            "0.001,0.01,0.1",
            "--horizon-c2",
            "3",
            "--dt",
            "0.05",
        ];
        args.extend([
            "--paths",
            "24",
            "--eps",
            "0.5,0.1,0.01",
            "--backend",
            "cpu",
            "--quiet",
            "--out",
            &d,
        ]);
        args.extend(extra);
        ensemble(&args)
    };
    // A threshold the sweep does not have is refused before anything runs.
    let o = sweep(&["--plot-eps", "0.2"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("invalid --plot-eps: 0.2 is not one of the sweep's thresholds (allowed: one of --eps: 0.5, 0.1, 0.01)"), "{err}");
    assert!(!dir.exists(), "a refused sweep created {d}");
    // Two of three cells, then `plot`: the rows so far, at the default ε (0.01).
    assert!(sweep(&["--max-cells", "2"]).status.success());
    assert!(!dir.join("sweep_plot.csv").exists(), "an unfinished sweep draws no plot itself");
    let (out, _) = ensemble_ok(&["plot", &d, "--quiet"]);
    assert!(out.contains("sweep_plot.png") && out.contains("sweep_plot.svg"), "{out}");
    let points = |dir: &Path| -> Vec<String> {
        std::fs::read_to_string(dir.join("sweep_plot.csv"))
            .unwrap()
            .lines()
            .skip(1)
            .map(String::from)
            .collect()
    };
    let so_far = points(&dir);
    assert_eq!(so_far.len(), 2, "{so_far:?}");
    assert!(so_far.iter().all(|l| l.starts_with("ε = 0.01,")), "{so_far:?}");
    // Finished with --plot-eps 0.5: plot without it draws 0.01 again, with it the sweep's own plot.
    assert!(sweep(&["--resume", "--plot-eps", "0.5"]).status.success());
    let own = points(&dir);
    assert_eq!(own.len(), 3, "{own:?}");
    assert!(own.iter().all(|l| l.starts_with("ε = 0.5,")), "{own:?}");
    ensemble_ok(&["plot", &d, "--quiet"]);
    assert!(points(&dir).iter().all(|l| l.starts_with("ε = 0.01,")));
    ensemble_ok(&["plot", &d, "--quiet", "--plot-eps", "0.5"]);
    assert_eq!(points(&dir), own);
    // A threshold the sweep does not have, --plot-eps on a run, and a directory holding
    // neither, are bad input naming what is wrong.
    let o = ensemble(&["plot", &d, "--plot-eps", "0.001"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr)
        .contains("invalid --plot-eps: 0.001 is not one of the sweep's thresholds"));
    let run = tmp_absent("plot-sweep-run");
    let r = run.display().to_string();
    ensemble_ok(&[
        "--paths",
        "8",
        "--t-end",
        "5",
        "--dt",
        "0.05",
        "--checkpoints",
        "5",
        "--backend",
        "cpu",
        "--quiet",
        "--out",
        &r,
    ]);
    let o = ensemble(&["plot", &r, "--plot-eps", "0.01"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr)
        .contains("invalid --plot-eps: given for the run directory"));
    let empty = tmpdir("plot-sweep-empty");
    let o = ensemble(&["plot", empty.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr)
        .contains("holds neither a run (summary.json) nor a sweep (sweep.json)"));
}

#[test]
fn two_numeric_parameters_give_a_heatmap() {
    let dir = tmp_absent("heat");
    let d = dir.display().to_string();
    let o = ensemble(&[
        "sweep",
        "--preset",
        "paper-star",
        "--c1",
        "0.2,0.5",
        "--c2",
        "1e-3..1e-2:log:3",
        "--horizon-c2",
        "3",
        "--dt",
        "0.05",
        "--paths",
        "24",
        "--backend",
        "cpu",
        "--quiet",
        "--out",
        &d,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let plot = std::fs::read_to_string(dir.join("sweep_plot.csv")).unwrap();
    let mut lines = plot.lines();
    assert_eq!(lines.next().unwrap(), "x,y,probability,wilson95_lo,wilson95_hi");
    assert_eq!(lines.count(), 6, "one cell per (c1, c2)");
    assert!(dir.join("sweep_plot.png").exists());
    // The log grid's middle value, 0.0031622776601683794, is labelled short enough to fit
    // beside the axis.
    let svg = std::fs::read_to_string(dir.join("sweep_plot.svg")).unwrap();
    let labels: Vec<&str> =
        svg.split("</text>").filter_map(|t| t.rsplit('>').next()).map(str::trim).collect();
    for want in ["0.001", "0.00316", "0.01", "0.2", "0.5"] {
        assert!(labels.contains(&want), "no label {want} in {labels:?}");
    }
    assert!(!svg.contains("0.0031622"), "a grid value's full digits as a label");
}

#[test]
fn sweep_shards_merge_into_the_whole_sweep() {
    let whole = tmp_absent("sw-whole");
    let run = |dir: &Path, extra: &[&str]| {
        let mut args: Vec<&str> = GRID.to_vec();
        let d = dir.display().to_string();
        args.extend(["--backend", "cpu", "--out", &d]);
        args.extend(extra);
        let o = ensemble(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    run(&whole, &[]);
    let parts: Vec<TestDir> = (0..3).map(|k| tmp_absent(&format!("sw-part{k}"))).collect();
    for (k, p) in parts.iter().enumerate() {
        run(p, &["--shard", &format!("{k}/3")]);
    }
    let merged = tmp_absent("sw-merged");
    let mut args = vec!["merge".to_string(), merged.display().to_string()];
    args.extend(parts.iter().map(|p| p.display().to_string()));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let o = ensemble(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(rows_without_wall(&whole), rows_without_wall(&merged));
    assert!(merged.join("sweep_plot.png").exists());
    // The merge draws the plot at the threshold and in the format asked for, and refuses
    // a threshold the sweep does not have before it writes anything.
    let again = tmp_absent("sw-merged-eps");
    let mut args = vec!["merge", "--plot-eps", "0.5", "--format", "svg", again.to_str().unwrap()];
    args.extend(parts.iter().map(|p| p.to_str().unwrap()));
    let o = ensemble(&args);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("0.5 is not one of the sweep's thresholds"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!again.exists());
    args[2] = "0.1";
    ensemble_ok(&args);
    assert!(again.join("sweep_plot.svg").exists() && !again.join("sweep_plot.png").exists());
    ensemble_ok(&["plot", whole.to_str().unwrap(), "--plot-eps", "0.1", "--quiet"]);
    assert_eq!(
        std::fs::read(whole.join("sweep_plot.csv")).unwrap(),
        std::fs::read(again.join("sweep_plot.csv")).unwrap()
    );
    assert_ne!(
        std::fs::read(merged.join("sweep_plot.csv")).unwrap(),
        std::fs::read(again.join("sweep_plot.csv")).unwrap()
    );
    assert!(!String::from_utf8_lossy(&o.stderr).contains("different arithmetic"));
    // One shard's directory draws its own cells' plot with `plot`.
    assert!(!parts[0].join("sweep_plot.csv").exists());
    ensemble_ok(&["plot", parts[0].to_str().unwrap(), "--quiet"]);
    assert!(std::fs::read_to_string(parts[0].join("sweep_plot.csv")).unwrap().lines().count() > 1);
    // A shard run in f64 merges with the others, with a note.
    let f64_part = tmp_absent("sw-part1-f64");
    run(&f64_part, &["--shard", "1/3", "--precision", "f64"]);
    let mixed = tmp_absent("sw-mixed");
    let o = ensemble(&[
        "merge",
        mixed.to_str().unwrap(),
        parts[0].to_str().unwrap(),
        f64_part.to_str().unwrap(),
        parts[2].to_str().unwrap(),
    ]);
    assert!(o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("different arithmetic (cpu f32, cpu f64;"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // A missing shard is named.
    let o = ensemble(&[
        "merge",
        merged.to_str().unwrap(),
        parts[0].to_str().unwrap(),
        parts[2].to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("1/3 missing"));
    // OUT forgotten: the first shard would become OUT, or OUT is another shard; both are
    // refused and leave the shard as it was. A merged sweep can be merged into again.
    let p = |k: usize| parts[k].to_str().unwrap();
    let before = std::fs::read(parts[0].join("sweep.csv")).unwrap();
    for (args, needle) in [
        (vec!["merge", p(0), p(0), p(1), p(2)], "is the shard"),
        (
            vec!["merge", f64_part.to_str().unwrap(), p(0), p(1), p(2)],
            "holds shard 1/3 of a sweep, which the merge would replace",
        ),
    ] {
        let o = ensemble(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains(needle), "expected '{needle}' in: {err}");
    }
    assert_eq!(std::fs::read(parts[0].join("sweep.csv")).unwrap(), before);
    ensemble_ok(&["merge", "--quiet", merged.to_str().unwrap(), p(0), p(1), p(2)]);
    assert_eq!(rows_without_wall(&whole), rows_without_wall(&merged));
}

#[test]
fn schemes_are_a_sweep_axis_with_their_own_column() {
    let dir = tmpdir("sweep-scheme");
    let d = dir.display().to_string();
    ensemble_ok(&[
        "sweep",
        "--preset",
        "paper-star",
        "--scheme",
        "em,lm,heun",
        "--t-end",
        "100",
        "--dt",
        "0.05",
        "--paths",
        "64",
        "--quiet",
        "--backend",
        "cpu",
        "--out",
        &d,
    ]);
    let text = std::fs::read_to_string(dir.join("sweep.csv")).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let col = header.iter().position(|&h| h == "scheme").expect("a scheme column");
    let q_col = header.iter().position(|&h| h == "final_phi_q50").unwrap();
    let rows: Vec<Vec<&str>> = text.lines().skip(1).map(|l| l.split(',').collect()).collect();
    let schemes: Vec<&str> = rows.iter().map(|r| r[col]).collect();
    assert_eq!(schemes.iter().filter(|&&s| s == "em").count(), 3, "{text}");
    assert!(schemes.contains(&"lm") && schemes.contains(&"heun"), "{text}");
    // Different schemes, different answers from the same noise.
    let medians: Vec<&str> = rows.iter().map(|r| r[q_col]).collect();
    assert_ne!(medians[0], medians[3], "{text}");
    assert_ne!(medians[3], medians[6], "{text}");
}

/// sweep_plot.csv's rows, each as (series, x, probability), and the sweep.csv rows at
/// ε = 0.01 as (scheme, graph, probability).
type Triples = Vec<(String, String, String)>;

fn plot_and_sweep_rows(dir: &Path) -> (Triples, Triples) {
    let plot = std::fs::read_to_string(dir.join("sweep_plot.csv")).unwrap();
    let plot = plot
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(String::from).collect::<Vec<_>>())
        .map(|r| (r[0].clone(), r[1].clone(), r[2].clone()));
    let text = std::fs::read_to_string(dir.join("sweep.csv")).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let c = |name: &str| header.iter().position(|&h| h == name).unwrap();
    let rows = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|r| r[c("eps")] == "0.01");
    (
        plot.collect(),
        rows.map(|r| {
            (r[c("scheme")].to_string(), r[c("graph")].to_string(), r[c("probability")].to_string())
        })
        .collect(),
    )
}

/// `--graph-seed` reaches every cell: a cell of a sweep of random trees is the run of
/// the same options, and another graph seed another scenario.
#[test]
fn the_graph_seed_reaches_every_cell() {
    let tree =
        ["--graph", "tree", "--agents", "6", "--targets", "random", "--init", "gaussian:0.5"];
    let rest = ["--dt", "0.05", "--t-end", "100", "--paths", "64", "--backend", "cpu", "--quiet"];
    let sweep = |seed: &str| {
        let dir = tmp_absent("graph-seed");
        let d = dir.display().to_string();
        ensemble_ok(
            &[
                &["sweep"],
                &tree[..],
                &["--graph-seed", seed, "--c1", "0.3,0.5"],
                &rest,
                &["--out", &d],
            ]
            .concat(),
        );
        let text = std::fs::read_to_string(dir.join("sweep.csv")).unwrap();
        let header: Vec<String> =
            text.lines().next().unwrap().split(',').map(String::from).collect();
        let col = |name: &str| header.iter().position(|h| h == name).unwrap();
        let row: Vec<String> = text.lines().nth(1).unwrap().split(',').map(String::from).collect();
        (
            row[col("c1")].clone(),
            row[col("eps")].clone(),
            row[col("converged")].clone(),
            row[col("scenario_hash")].clone(),
        )
    };
    let (c1, eps, converged, hash) = sweep("3");
    assert_eq!((c1.as_str(), eps.as_str()), ("0.3", "0.1"));
    let run = tmp_absent("graph-seed-run");
    let r = run.display().to_string();
    ensemble_ok(
        &[&tree[..], &["--graph-seed", "3", "--c1", "0.3"], &rest, &["--out", &r]].concat(),
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["scenario_hash"].as_str().unwrap(), hash);
    assert_eq!(summary["convergence"][0]["converged"].as_u64().unwrap().to_string(), converged);
    assert_ne!(sweep("4").3, hash, "another graph seed, another tree and targets");
}

/// `--recentre` reaches the cells, as it reaches a run: a file's a(0) off the targets'
/// centroid is refused without it.
#[test]
fn a_sweep_takes_recentre() {
    let dir = tmp_absent("recentre");
    let a0 = dir.with_extension("txt");
    std::fs::write(&a0, "0 0\n1 0\n0 1\n1 1\n3 3\n").unwrap();
    let init = format!("file:{}", a0.display());
    let d = dir.display().to_string();
    let args = [
        "sweep", "--init", &init, "--c1", "0.3,0.5", "--paths", "8", "--t-end", "10", "--dt",
        "0.05",
    ];
    let tail = ["--backend", "cpu", "--quiet", "--out", &d];
    let o = ensemble(&[&args[..], &tail].concat());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("--recentre"), "{err}");
    ensemble_ok(&[&args[..], &["--recentre"], &tail].concat());
    assert_eq!(rows_without_wall(&dir).len(), 1 + 2 * 3, "two cells, three thresholds");
}

#[test]
fn a_sweep_of_graphs_or_schemes_only_is_plotted_by_category() {
    let dir = tmpdir("sweep-categories");
    let d = dir.display().to_string();
    let base = [
        "sweep",
        "--init",
        "gaussian:0.2",
        "--c2",
        "0.02",
        "--t-end",
        "150",
        "--dt",
        "0.05",
        "--paths",
        "60",
        "--quiet",
    ];
    let run = |extra: &[&str]| {
        let mut a = base.to_vec();
        a.extend(["--backend", "cpu", "--out", &d]);
        a.extend(extra);
        ensemble_ok(&a)
    };
    // Schemes only: one point per scheme, named, in the order given (not NaN).
    run(&["--scheme", "lm,em,heun"]);
    let (plot, cells) = plot_and_sweep_rows(&dir);
    assert_eq!(
        plot.iter().map(|r| r.1.as_str()).collect::<Vec<_>>(),
        ["lm", "em", "heun"],
        "{plot:?}"
    );
    for (p, c) in plot.iter().zip(&cells) {
        assert_eq!((&p.1, &p.2), (&c.0, &c.2), "the plot's probability is the cell's");
    }
    assert!(
        cells.iter().any(|c| c.2 != "0"),
        "{cells:?}: nothing converged, the check would be empty"
    );
    // Graphs × schemes: categories on x, one series per scheme (no heatmap of words).
    std::fs::remove_dir_all(&dir).unwrap();
    run(&["--graph", "star,circle", "--scheme", "em,lm"]);
    let (plot, cells) = plot_and_sweep_rows(&dir);
    assert_eq!(plot.len(), 4, "{plot:?}");
    for c in &cells {
        assert!(
            plot.contains(&(format!("scheme={}", c.0), c.1.clone(), c.2.clone())),
            "{c:?} not in {plot:?}"
        );
    }
    // A scheme beside one numeric parameter: lines against it, one per scheme.
    std::fs::remove_dir_all(&dir).unwrap();
    run(&["--scheme", "em,lm", "--c1", "0.3,0.5"]);
    let (plot, _) = plot_and_sweep_rows(&dir);
    assert_eq!(
        plot.iter().map(|r| (r.0.as_str(), r.1.as_str())).collect::<Vec<_>>(),
        [("scheme=em", "0.3"), ("scheme=em", "0.5"), ("scheme=lm", "0.3"), ("scheme=lm", "0.5")]
    );
    // One cell: no plot, and a note that says why.
    std::fs::remove_dir_all(&dir).unwrap();
    let mut a = base.to_vec();
    a.retain(|&x| x != "--quiet");
    a.extend(["--backend", "cpu", "--out", &d]);
    let (_, err) = ensemble_ok(&a);
    assert!(err.contains("no sweep plot: the sweep varies no parameter"), "{err}");
    assert!(!dir.join("sweep_plot.csv").exists());
    // A bad figure size is refused before any cell runs.
    std::fs::remove_dir_all(&dir).unwrap();
    let mut a = base.to_vec();
    a.extend(["--backend", "cpu", "--out", &d, "--c1", "0.1,0.2", "--height", "20"]);
    let o = ensemble(&a);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("100 ..= 8000 pixels"));
    assert!(!dir.exists(), "a refused sweep ran");
}

#[test]
fn dt_check_reruns_each_cell_at_half_the_step_and_records_it() {
    let dir = tmpdir("sweep-dtcheck");
    let d = dir.display().to_string();
    let grid = [
        "sweep", "--graph", "star", "--dt", "0.2,0.1", "--t-end", "400", "--c2", "0.01", "--eps",
        "0.1,0.05", "--paths", "200",
    ];
    let with = |extra: &[&str]| {
        let mut a = grid.to_vec();
        a.extend(["--quiet", "--backend", "cpu", "--out", &d]);
        a.extend(extra);
        ensemble_ok(&a).0
    };
    // Unchecked first; asking for the check on resume reruns every cell, checked.
    let out = with(&[]);
    assert!(out.contains("2 run now"), "{out}");
    let text = std::fs::read_to_string(dir.join("sweep.csv")).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|&h| h == name).unwrap();
    let (ph, z, moved) = (col("probability_half_dt"), col("z_half_dt"), col("moved_half_dt"));
    assert!(text.lines().skip(1).all(|l| l.split(',').nth(ph) == Some("")), "{text}");
    let out = with(&["--resume", "--dt-check"]);
    assert!(out.contains("2 run now, 0 already done"), "{out}");
    let text = std::fs::read_to_string(dir.join("sweep.csv")).unwrap();
    for row in text.lines().skip(1) {
        let f: Vec<&str> = row.split(',').collect();
        let p: f64 = f[ph].parse().unwrap_or_else(|_| panic!("{row}"));
        assert!((0.0..=1.0).contains(&p), "{row}");
        let z: f64 = f[z].parse().unwrap();
        assert_eq!(f[moved], (z.abs() > 1.96).to_string(), "{row}");
    }
    // A checked sweep resumed is complete, with or without the flag.
    assert!(with(&["--resume", "--dt-check"]).contains("0 run now, 2 already done"));
    assert!(with(&["--resume"]).contains("0 run now, 2 already done"));
}

/// Cells sharing a GPU dispatch save their progress together, after the same batch: a
/// sweep killed outright keeps each cell's last save, and `--resume` continues each cell
/// on its own, to the sweep of an uninterrupted run (the same bits as the group's).
#[test]
#[cfg(all(unix, feature = "gpu"))]
fn cells_sharing_a_dispatch_killed_outright_keep_their_last_save_and_resume_continues_them() {
    use std::os::unix::process::ExitStatusExt;
    if test_context().is_none() {
        return;
    }
    let (killed, whole) = (tmp_absent("cells-killed"), tmp_absent("cells-killed-whole"));
    let (k, w) = (killed.display().to_string(), whole.display().to_string());
    let args = [
        "sweep",
        "--c1",
        "0.2,0.6",
        "--paths",
        "2000",
        "--batch",
        "64",
        "--t-end",
        "200",
        "--dt",
        "0.05",
        "--backend",
        "gpu",
        "--cells-per-dispatch",
        "2",
        "--save-paths",
        "--quiet",
    ];
    let o = ensemble_signalled_when(
        &[&args[..], &["--out", &k, "--save-every", "0"]].concat(),
        libc::SIGKILL,
        |_| killed.join("cell-1.partial.json").exists(),
    );
    assert_eq!(
        o.status.signal(),
        Some(libc::SIGKILL),
        "the sweep ended before the kill: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let done = |c: usize| {
        let kept: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(killed.join(format!("cell-{c}.partial.json"))).unwrap(),
        )
        .unwrap();
        kept["paths_done"].as_u64().unwrap()
    };
    let (d0, d1) = (done(0), done(1));
    assert!(
        d0 > 0 && d0 < 2000 && d0.is_multiple_of(64) && d1 <= d0 && d1 + 64 >= d0,
        "saved after {d0} and {d1} paths"
    );
    assert!(!killed.join("sweep.csv").exists());
    let (out, _) = ensemble_ok(&[&args[..], &["--out", &k, "--resume"]].concat());
    assert!(out.contains("2 run now"), "{out}");
    ensemble_ok(&[&args[..], &["--out", &w]].concat());
    assert_eq!(rows_without_wall(&killed), rows_without_wall(&whole));
    for f in ["paths-cell-0.csv", "paths-cell-1.csv"] {
        assert!(
            std::fs::read(killed.join(f)).unwrap() == std::fs::read(whole.join(f)).unwrap(),
            "{f} differs"
        );
    }
    assert_eq!(
        dir_contents(&killed).keys().collect::<Vec<_>>(),
        dir_contents(&whole).keys().collect::<Vec<_>>()
    );
}

/// On a GPU, cells that differ only in c1 and c2 share dispatches (by default, and as
/// many as --cells-per-dispatch allows), and so do their reruns at dt/2: the same
/// sweep.csv as one cell at a time, also when stopped and resumed mid-grid. Cells of
/// another graph never join them.
#[test]
#[cfg(feature = "gpu")]
fn cells_sharing_a_dispatch_give_the_same_sweep_as_one_at_a_time() {
    if test_context().is_none() {
        return;
    }
    let (one, all, three) = (tmp_absent("cells-1"), tmp_absent("cells-64"), tmp_absent("cells-3"));
    let run = |dir: &Path, extra: &[&str]| {
        let d = dir.display().to_string();
        let mut args = vec![
            "sweep",
            "--graph",
            "star,circle",
            "--c1",
            "0.2,0.6",
            "--c2",
            "1e-2,1e-1",
            "--t-end",
            "10",
            "--dt",
            "0.05",
            "--paths",
            "300",
            "--checkpoints",
            "5",
            "--dt-check",
            "--save-paths",
            "--quiet",
            "--backend",
            "gpu",
            "--out",
            &d,
        ];
        args.extend(extra);
        let o = ensemble(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8(o.stdout).unwrap()
    };
    let out = run(&one, &["--cells-per-dispatch", "1"]);
    assert!(out.contains("8 run now,"), "{out}");
    // Up to 64: all four cells of a graph together (two groups). (The default is that
    // on a hardware GPU, and one at a time on lavapipe.)
    let out = run(&all, &["--cells-per-dispatch", "64"]);
    assert!(out.contains("8 run now (in 2 groups sharing a dispatch)"), "{out}");
    assert_eq!(rows_without_wall(&one), rows_without_wall(&all));
    // Three at a time, stopped after five cells (the star's 3 + 1, then one circle cell)
    // and resumed (the circle's other three together).
    let out = run(&three, &["--cells-per-dispatch", "3", "--max-cells", "5"]);
    assert!(out.contains("5 run now (in 3 groups") && out.contains("stopped early"), "{out}");
    let out = run(&three, &["--cells-per-dispatch", "3", "--resume"]);
    assert!(
        out.contains("3 run now (in 1 group sharing") && out.contains("5 already done"),
        "{out}"
    );
    assert_eq!(rows_without_wall(&one), rows_without_wall(&three));
    // Each cell's paths, streamed from the group's batches, are the cell's run alone.
    for k in 0..8 {
        let name = formation_ensemble::sweep::cell_paths_name(k);
        let alone = std::fs::read(one.join(&name)).unwrap();
        assert_eq!(alone.iter().filter(|b| **b == b'\n').count(), 301, "cell {k}");
        assert!(
            std::fs::read(all.join(&name)).unwrap() == alone
                && std::fs::read(three.join(&name)).unwrap() == alone,
            "cell {k}"
        );
    }
    // Not trivially: every cell was checked at dt/2, and the cells' answers differ.
    let rows = rows_without_wall(&one);
    assert!(rows[1..].iter().all(|r| !r.split(',').nth(18).unwrap().is_empty()), "{rows:?}");
    assert_ne!(rows[1].split(',').nth(24), rows[4].split(',').nth(24), "{rows:?}");
    // A group size of 0 is refused.
    let o = ensemble(&[
        "sweep",
        "--c1",
        "0.2,0.6",
        "--cells-per-dispatch",
        "0",
        "--out",
        &one.display().to_string(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--cells-per-dispatch"));
}

/// A sweep of dt at one --t-end: the cells whose T is not a whole number of steps say so
/// (their horizon differs from the others'), and each cell's line shows the T it ran.
#[test]
fn a_sweep_tells_which_cells_horizon_moved() {
    let dir = tmp_absent("horizon");
    let d = dir.display().to_string();
    let args = [
        "sweep",
        "--dt",
        "0.3,0.25",
        "--t-end",
        "1",
        "--paths",
        "4",
        "--backend",
        "cpu",
        "--out",
        &d,
    ];
    let (_, err) = ensemble_ok(&args);
    assert!(
        err.contains("note: in 1 of 2 cells T is not a whole number of steps of dt")
            && err.contains("cell 0 (dt = 0.3) ends at T = 0.9 for 1 ("),
        "{err}"
    );
    assert!(err.contains("dt 0.3 (em) T 0.9: ") && err.contains("dt 0.25 (em) T 1: "), "{err}");
    let (_, err) = ensemble_ok(&[&args[..], &["--quiet", "--resume"]].concat());
    assert!(err.is_empty(), "{err}");
    // --horizon-c2 rounds T = K/c2 by design and says nothing.
    let other = tmp_absent("horizon-c2");
    let o = other.display().to_string();
    let (_, err) = ensemble_ok(&[
        "sweep",
        "--c2",
        "0.3,0.7",
        "--horizon-c2",
        "5",
        "--dt",
        "0.5",
        "--paths",
        "4",
        "--backend",
        "cpu",
        "--out",
        &o,
    ]);
    assert!(!err.contains("whole number of steps"), "{err}");
}

/// `sweep --save-paths`: each cell's paths.csv is the run of that cell's scenario with
/// --save-paths, byte for byte; a finished cell without one runs again on --resume; shards
/// of such a sweep merge with every cell's file, and only some of them is refused.
#[test]
fn a_sweep_saves_each_cells_paths() {
    const CELLS: [&str; 13] = [
        "sweep",
        "--c1",
        "0.1,0.3",
        "--paths",
        "50",
        "--init",
        "gaussian:0.5",
        "--t-end",
        "5",
        "--dt",
        "0.05",
        "--checkpoints",
        "5",
    ];
    let sweep = |dir: &Path, extra: &[&str]| {
        let d = dir.display().to_string();
        ensemble_ok(&[&CELLS[..], &["--backend", "cpu", "--quiet", "--out", &d], extra].concat()).0
    };
    let (whole, alone) = (tmp_absent("sp-whole"), tmp_absent("sp-alone"));
    let out = sweep(&whole, &["--save-paths", "--max-cells", "1"]);
    assert!(out.contains("paths-cell-K.csv (each finished cell's paths, K = 0..1)"), "{out}");
    assert!(
        whole.join("paths-cell-0.csv").exists() && !whole.join("paths-cell-1.csv").exists(),
        "only the cell that ran"
    );
    let out = sweep(&whole, &["--save-paths", "--resume"]);
    assert!(out.contains("1 run now, 1 already done"), "{out}");
    let a = alone.display().to_string();
    ensemble_ok(
        &[
            &CELLS[3..],
            &["--c1", "0.3", "--backend", "cpu", "--quiet", "--save-paths", "--out", &a],
        ]
        .concat(),
    );
    let cell1 = std::fs::read(whole.join("paths-cell-1.csv")).unwrap();
    assert_eq!(cell1, std::fs::read(alone.join("paths.csv")).unwrap());
    // A finished cell that lost its file runs again to write it; without --save-paths
    // nothing runs.
    std::fs::remove_file(whole.join("paths-cell-1.csv")).unwrap();
    assert!(sweep(&whole, &["--resume"]).contains("0 run now, 2 already done"));
    assert!(sweep(&whole, &["--resume", "--save-paths"]).contains("1 run now, 1 already done"));
    assert_eq!(std::fs::read(whole.join("paths-cell-1.csv")).unwrap(), cell1);

    // Shards: each writes its cells' files; the merge copies every cell's.
    let parts: Vec<_> = (0..2).map(|k| tmp_absent(&format!("sp-part{k}"))).collect();
    for (k, p) in parts.iter().enumerate() {
        sweep(p, &["--save-paths", "--shard", &format!("{k}/2")]);
    }
    let merged = tmp_absent("sp-merged");
    let m = merged.display().to_string();
    let shards: Vec<String> = parts.iter().map(|p| p.display().to_string()).collect();
    let (out, _) = ensemble_ok(&["merge", &m, &shards[0], &shards[1], "--quiet"]);
    assert!(out.contains("paths-cell-K.csv (each cell's paths)"), "{out}");
    for k in 0..2 {
        let name = format!("paths-cell-{k}.csv");
        assert_eq!(
            std::fs::read(merged.join(&name)).unwrap(),
            std::fs::read(whole.join(&name)).unwrap(),
            "{name}"
        );
    }
    // A shard without its cells' files: refused, naming them; --no-paths merges sweep.csv alone.
    std::fs::remove_file(parts[1].join("paths-cell-1.csv")).unwrap();
    let again = tmp_absent("sp-again");
    let g = again.display().to_string();
    let o = ensemble(&["merge", &g, &shards[0], &shards[1]]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("1 cell has its paths-cell-K.csv (sweep --save-paths) but cell 1 has none"),
        "{err}"
    );
    assert!(!again.exists(), "a refused merge creates nothing");
    ensemble_ok(&["merge", &g, &shards[0], &shards[1], "--no-paths", "--quiet"]);
    assert!(again.join("sweep.csv").exists() && !again.join("paths-cell-0.csv").exists());
    assert_eq!(rows_without_wall(&again), rows_without_wall(&whole));
    // Merged again without the files, a merge that had them keeps none of the old ones.
    ensemble_ok(&["merge", &m, &shards[0], &shards[1], "--no-paths", "--quiet"]);
    assert!(!merged.join("paths-cell-0.csv").exists() && !merged.join("paths-cell-1.csv").exists());
    // A merge that cannot write all its files (sweep.json's temporary blocked, as on a full
    // disk) leaves OUT as it was: no cell file copied in beside the earlier sweep.csv.
    std::fs::copy(whole.join("paths-cell-1.csv"), parts[1].join("paths-cell-1.csv")).unwrap();
    let before = dir_contents(&merged);
    let blocked = merged.join(format!(".sweep.json.{}.tmp", std::process::id()));
    std::fs::create_dir(&blocked).unwrap();
    let dirs = [parts[0].to_path_buf(), parts[1].to_path_buf()];
    let e = formation_ensemble::sweep::merge_sweep(&merged, "merge OUT", &dirs, false).unwrap_err();
    assert!(e.to_string().contains("sweep.json"), "{e}");
    std::fs::remove_dir(&blocked).unwrap();
    assert_eq!(dir_contents(&merged), before, "OUT changed, or a temporary was left");
    formation_ensemble::sweep::merge_sweep(&merged, "merge OUT", &dirs, false).unwrap();
    assert_eq!(std::fs::read(merged.join("paths-cell-1.csv")).unwrap(), cell1);
}

/// A sweep killed outright (no handler runs) keeps its finished cells and what the last
/// save of its running cell held; `--resume` continues that cell, to the sweep of an
/// uninterrupted run.
#[test]
#[cfg(unix)]
fn a_sweep_killed_outright_keeps_its_running_cells_last_save_and_resume_continues_it() {
    use std::os::unix::process::ExitStatusExt;
    let (killed, whole) = (tmp_absent("sweep-killed"), tmp_absent("sweep-killed-whole"));
    let k = killed.display().to_string();
    let args = TWO_CELLS;
    let o = ensemble_signalled_when(
        &[&args[..], &["--quiet", "--out", &k, "--save-every", "0"]].concat(),
        libc::SIGKILL,
        |_| killed.join("cell-1.partial.json").exists(),
    );
    assert_eq!(o.status.signal(), Some(libc::SIGKILL), "{}", String::from_utf8_lossy(&o.stderr));
    let kept: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(killed.join("cell-1.partial.json")).unwrap())
            .unwrap();
    let done = kept["paths_done"].as_u64().unwrap();
    assert!(done > 0 && done < 3000 && done.is_multiple_of(64), "saved after {done} paths");
    assert_eq!(rows_without_wall(&killed).len(), 4, "cell 0's rows (a header and three ε)");
    // Not without --resume: what finished would be lost.
    bad_input(&[&args[..], &["--out", &k]].concat(), "sweep.csv already exists");
    resumes_to_the_whole_sweep(&args, &killed, &whole);
    assert_eq!(
        dir_contents(&killed).keys().collect::<Vec<_>>(),
        dir_contents(&whole).keys().collect::<Vec<_>>()
    );
}

#[test]
#[cfg(unix)]
fn a_stopped_sweep_keeps_its_part_done_cell_and_resume_continues_it() {
    let (stopped, whole) = (tmp_absent("sweep-stopped"), tmp_absent("sweep-whole"));
    let s = stopped.display().to_string();
    let args = TWO_CELLS;
    fn at<'a>(args: &[&'a str], d: &'a str) -> Vec<&'a str> {
        [args, &["--quiet", "--out", d]].concat()
    }
    // SIGTERM while cell 1 runs: once cell 0 is in sweep.csv and cell 1's rows reach the disk.
    let o = ensemble_signalled_when(&[&args[..], &["--out", &s]].concat(), libc::SIGTERM, |_| {
        stopped.join("sweep.csv").exists() && temp_file_growing(&stopped, "paths-cell-1.csv", 8192)
    });
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(1), "a sweep stopped by a signal fails: {out}{err}");
    assert!(
        out.contains("1 run now") && err.contains("interrupted: the sweep stopped"),
        "{out}{err}"
    );
    assert!(err.contains("cell 1: stopped after"), "{err}");
    let kept: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(stopped.join("cell-1.partial.json")).unwrap(),
    )
    .unwrap();
    let done = kept["paths_done"].as_u64().unwrap();
    assert!(done > 0 && done < 3000, "{done}");
    let rows =
        std::fs::read_to_string(stopped.join("paths-cell-1.partial.csv")).unwrap().lines().count()
            - 1;
    assert_eq!(rows as u64, done);
    // What cannot continue the kept paths, on copies of the stopped sweep. Another grid,
    // and a sweep without --resume (also with only the kept cell, no sweep.csv), are
    // refused before anything changes.
    let copy = tmp_absent("sweep-stopped-copy");
    let c = copy.display().to_string();
    copy_dir(&stopped, &copy);
    let before = dir_contents(&copy);
    let with = |i: usize, v: &'static str| {
        let mut a = [&at(&args, &c)[..], &["--resume"]].concat();
        a[i] = v;
        a
    };
    assert_eq!((args[2], args[4]), ("0.001,0.002", "3000"));
    bad_input(
        &with(2, "0.001,0.003"),
        "holds another sweep (--c2: 0.001,0.002 there, 0.001,0.003 here)",
    );
    bad_input(&with(4, "2000"), "(base paths: 3000 there, 2000 here)");
    bad_input(
        &[&at(&args, &c)[..], &["--resume", "--shard", "0/2"]].concat(),
        "(--shard: none there, 0/2 here)",
    );
    bad_input(&at(&args, &c), "sweep.csv already exists");
    std::fs::remove_file(copy.join("sweep.csv")).unwrap();
    bad_input(&at(&args, &c), "holds the kept paths of an interrupted sweep");
    assert!(
        dir_contents(&copy).len() == before.len() - 1
            && dir_contents(&copy).iter().all(|(f, b)| before[f] == *b)
    );
    // Kept paths of other arithmetic, or an unreadable kept file, are said to run again.
    let (copy, torn) = (tmp_absent("sweep-stopped-f64"), tmp_absent("sweep-stopped-torn"));
    let (c, t) = (copy.display().to_string(), torn.display().to_string());
    copy_dir(&stopped, &copy);
    copy_dir(&stopped, &torn);
    std::fs::write(torn.join("cell-1.partial.json"), "{\"schema\": ").unwrap();
    let noted = |d: &str, extra: &[&str]| {
        let mut a: Vec<&str> = [&args[..], &["--out", d, "--resume"], extra].concat();
        a.retain(|x| *x != "--save-paths");
        let (out, err) = ensemble_ok(&a);
        assert!(out.contains("1 run now, 1 already done"), "{out}");
        err
    };
    let err = noted(&c, &["--precision", "f64"]);
    let says =
        format!("note: the {done} kept paths of cell 1 ran on cpu f32, this sweep on cpu f64, so its 3000 paths run again from the start");
    assert!(err.contains(&says), "{err}");
    let err = noted(&t, &[]);
    let says = "note: cell 1's cell-1.partial.json cannot be read, line 1: the file ends early, cut off or half-written (EOF while parsing a value), so its 3000 paths run again from the start";
    assert!(err.contains(says), "{err}");
    assert!(
        !torn.join("cell-1.partial.json").exists() && !copy.join("cell-1.partial.json").exists()
    );
    // Resumed: cell 1 runs its other paths, to the sweep of an uninterrupted run.
    resumes_to_the_whole_sweep(&args, &stopped, &whole);
    // Stopped in its first cell, a sweep names no sweep.csv it has not written.
    let first = tmp_absent("sweep-first");
    let f = first.display().to_string();
    let o = ensemble_signalled_when(&[&args[..], &["--out", &f]].concat(), libc::SIGTERM, |_| {
        temp_file_growing(&first, "paths-cell-0.csv", 0)
    });
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{out}{err}");
    assert!(out.contains("0 run now, 0 already done (stopped early: --resume continues); no cell finished yet, so no sweep.csv"), "{out}");
    assert!(!out.contains("paths-cell-K.csv") && !first.join("sweep.csv").exists(), "{out}");
}

/// Ctrl-C in the pilot run of the cost estimate (long for a large system) stops the sweep
/// with its own message and status 1, before any cell runs or any file is written.
#[test]
#[cfg(unix)]
fn a_sweep_stopped_in_its_cost_estimate_says_so_and_writes_nothing() {
    let dir = tmp_absent("sweep-pilot-stopped");
    let d = dir.display().to_string();
    let args = [
        "sweep",
        "--graph",
        "circle",
        "--agents",
        "2000",
        "--targets",
        "polygon",
        "--init",
        "gaussian:0.5",
        "--c2",
        "0.01,0.02",
    ];
    let args = [&args[..], &["--paths", "2000", "--t-end", "100", "--backend", "cpu", "--out", &d]]
        .concat();
    // The directory exists before the pilot starts, and the stop is in place before it.
    let o = ensemble_signalled_when(&args, libc::SIGINT, |_| dir.exists());
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{out}{err}");
    assert!(err.contains("interrupted during the sweep's cost estimate, before any cell ran: nothing was written"), "{err}");
    assert!(!err.contains("path-steps") && out.is_empty(), "{out}{err}");
    assert!(!dir.exists(), "nothing written, not even the directory it made");
}

/// A sweep stopped in a cell's step-size check keeps the cell's paths (all of them) and
/// `--resume` runs the check alone, to the sweep.csv and paths file of an uninterrupted
/// sweep. The library's sweep, stopped through its stop flag once the progress bar is past
/// the cell's own paths (a signal cannot be timed into the check from outside).
#[test]
fn a_sweep_stopped_in_a_step_size_check_keeps_the_cells_paths_and_resume_runs_the_check() {
    use formation_ensemble::cpu::backend::Precision;
    use formation_ensemble::rundir::RunDir;
    use formation_ensemble::runner::{Engine, RunOptions};
    use formation_ensemble::scenario::Scenario;
    use formation_ensemble::sweep::{
        load_finished, parse_values, run_sweep, Grid, Param, SweepOptions,
    };
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    let base = Scenario { paths: 1000, t_end: 100.0, ..Scenario::default() };
    let mut grid = Grid::default();
    grid.set(Param::C2, parse_values(Param::C2, "0.001").unwrap());
    let cells = grid.resolve_cells(&base).unwrap();
    let engine = Engine::Cpu(Precision::F32);
    let own = base.paths * cells[0].grid.steps as u64;
    let sweep = |d: &Path, stop_in_check: bool, resume: bool| {
        let dir = RunDir::create(d, "sweep --out").unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let bar = indicatif::ProgressBar::hidden();
        let watch = stop_in_check.then(|| {
            let (stop, bar) = (stop.clone(), bar.clone());
            std::thread::spawn(move || {
                while bar.position() <= own && !bar.is_finished() {
                    std::thread::sleep(std::time::Duration::from_millis(1));
                }
                stop.store(true, Ordering::Relaxed);
            })
        });
        let mut on_cell =
            |_: usize,
             _: &Scenario,
             _: &formation_ensemble::stats::Accumulator,
             _: Option<&formation_ensemble::report::DtCheck>| {};
        let opts = SweepOptions {
            finished: load_finished(
                &dir,
                resume,
                &formation_ensemble::sweep::SweepMeta::new(&base, &grid, &cells, None),
            )
            .unwrap(),
            max_cells: None,
            run: RunOptions {
                batch: Some(32),
                stop: Some(stop),
                bar: Some(bar.clone()),
                ..RunOptions::default()
            },
            on_cell: &mut on_cell,
            shard: None,
            dt_check: true,
            cells_per_dispatch: 1,
            save_paths: true,
            resume,
            notice: &mut |line| panic!("no kept paths start over here: {line}"),
        };
        let report = run_sweep(&base, &grid, &cells, &engine, &dir, opts).unwrap();
        bar.finish();
        if let Some(w) = watch {
            w.join().unwrap();
        }
        report
    };
    let (stopped, whole) = (tmp_absent("sweep-check-stopped"), tmp_absent("sweep-check-whole"));
    let report = sweep(&stopped, true, false);
    assert!(report.partial && report.ran == 0, "stopped in the check: {} ran", report.ran);
    assert_eq!(report.kept, vec![(0, 1000, 1000)], "the cell's paths are all kept");
    assert!(!stopped.join("sweep.csv").exists() && !stopped.join("paths-cell-0.csv").exists());
    let rows =
        std::fs::read_to_string(stopped.join("paths-cell-0.partial.csv")).unwrap().lines().count()
            - 1;
    assert_eq!(rows, 1000);
    let report = sweep(&stopped, false, true);
    assert!(!report.partial && report.ran == 1, "resumed");
    sweep(&whole, false, false);
    assert_eq!(rows_without_wall(&stopped), rows_without_wall(&whole));
    assert!(
        rows_without_wall(&whole)[1].split(',').any(|v| v == "true" || v == "false"),
        "the row holds a check"
    );
    assert!(
        std::fs::read(stopped.join("paths-cell-0.csv")).unwrap()
            == std::fs::read(whole.join("paths-cell-0.csv")).unwrap()
    );
    assert!(
        !stopped.join("cell-0.partial.json").exists()
            && !stopped.join("paths-cell-0.partial.csv").exists()
    );
}

/// Two processes never write one directory: a second sweep (or run) into the directory
/// of a sweep still running is refused as bad input before it does anything, so two
/// resumes at once cannot overwrite each other's rows; once the first has stopped, the
/// directory is free again.
#[cfg(unix)]
#[test]
fn a_directory_a_sweep_is_writing_is_refused_to_a_second_process() {
    let dir = tmp_absent("sweep-busy");
    let d = dir.display().to_string();
    let args = [&TWO_CELLS[..], &["--out", &d]].concat();
    let mut second = None;
    let o = ensemble_signalled_when(&args, libc::SIGTERM, |_| {
        if !temp_file_growing(&dir, "paths-cell-0.csv", 0) {
            return false;
        }
        second = Some((
            ensemble(&[&args[..], &["--resume", "--quiet"]].concat()),
            ensemble(&["run", "--paths", "10", "--out", &d, "--quiet"]),
        ));
        true
    });
    assert_eq!(
        o.status.code(),
        Some(1),
        "the first sweep, stopped: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let (sweep, run) = second.expect("the second commands ran while the sweep did");
    for o in [sweep, run] {
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(
            err.contains(&format!("{d} is being written by another ensemble process")),
            "{err}"
        );
    }
    ensemble_ok(&[&args[..], &["--resume", "--quiet"]].concat());
    assert!(dir.join("sweep.csv").exists());
}

/// `ensemble plot` draws a sweep's plot while the sweep still writes its directory (so a
/// long sweep can be looked at), and refuses to add figures to a run another process is
/// writing (they go into its manifest). The writers here hold the directories' locks.
#[test]
fn a_running_sweep_can_be_plotted_and_a_running_run_cannot() {
    use formation_ensemble::rundir::RunDir;
    let (sweep, run) = (tmp_absent("plot-busy-sweep"), tmp_absent("plot-busy-run"));
    let (s, r) = (sweep.display().to_string(), run.display().to_string());
    let small = ["--paths", "32", "--t-end", "5", "--dt", "0.05", "--backend", "cpu", "--quiet"];
    ensemble_ok(&[&["sweep", "--c2", "0.01,0.02", "--out", &s][..], &small[..]].concat());
    ensemble_ok(&[&["run", "--out", &r][..], &small[..]].concat());
    std::fs::remove_file(sweep.join("sweep_plot.png")).unwrap();
    let _writers =
        (RunDir::create(&sweep, "sweep --out").unwrap(), RunDir::create(&run, "--out").unwrap());
    let (out, _) = ensemble_ok(&["plot", &s]);
    assert!(out.contains("sweep_plot.png") && sweep.join("sweep_plot.png").exists(), "{out}");
    bad_input(&["plot", &r], "is being written by another ensemble process");
    assert!(!run.join("phi_band.png").exists());
}

#[test]
fn a_sweep_resume_refuses_cells_whose_input_file_reads_otherwise_now() {
    let dir = tmpdir("sweep-inputs");
    let (edges, out) = (dir.join("edges.txt"), dir.join("sweep"));
    std::fs::write(&edges, "0 1\n1 2\n2 3\n3 4\n").unwrap();
    let graph = format!("file:{}", edges.display());
    let o = out.display().to_string();
    let args = [
        "sweep",
        "--graph",
        &graph,
        "--c2",
        "0.001,0.01",
        "--paths",
        "16",
        "--t-end",
        "5",
        "--out",
        &o,
        "--quiet",
    ];
    let args = [&args[..], &["--backend", "cpu"]].concat();
    ensemble_ok(&args);
    let before = dir_contents(&out);
    let meta: serde_json::Value = serde_json::from_slice(&before["sweep.json"]).unwrap();
    assert_eq!(meta["inputs"].as_array().map(Vec::len), Some(1), "each file once: {meta}");
    std::fs::write(&edges, "0 1\n0 2\n0 3\n0 4\n").unwrap();
    let resume = [&args[..], &["--resume"]].concat();
    let err = bad_input(&resume, "holds another sweep");
    assert!(
        err.contains(&format!("--graph {graph}: values ")) && err.contains(" there, "),
        "{err}"
    );
    assert_eq!(dir_contents(&out), before, "a refused resume changed the sweep");
}
