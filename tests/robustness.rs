//! What a new user ran into (issue 11), each reproduced: reused and damaged files, late
//! failures, leftovers of interrupted runs, messages and exit codes, and flags that every
//! computing subcommand shares.

mod common;
use common::*;

use std::path::Path;

const QUICK: [&str; 12] = [
    "--paths",
    "40",
    "--init",
    "gaussian:0.5",
    "--dt",
    "0.05",
    "--t-end",
    "5",
    "--checkpoints",
    "5",
    "--backend",
    "cpu",
];

fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

#[test]
fn a_reused_out_directory_holds_only_the_last_runs_files() {
    let dir = tmpdir("reuse");
    let d = dir.display().to_string();
    // A 2-D run with paths.csv and its figures, then a 3-D run without either.
    let mut first = QUICK.to_vec();
    first.extend(["--quiet", "--save-paths", "--plot", "--out", &d]);
    ensemble_ok(&first);
    assert!(
        dir.join("paths.csv").exists()
            && dir.join("formation.json").exists()
            && dir.join("phi_band.png").exists()
    );
    std::fs::write(dir.join("notes.txt"), "mine").unwrap();
    let mut second = QUICK.to_vec();
    // Another scenario: replacing it is asked for.
    second.extend(["--targets", "random", "--dim", "3", "--quiet", "--overwrite", "--out", &d]);
    ensemble_ok(&second);
    let have = names(&dir);
    assert_eq!(
        have,
        ["manifest.json", "notes.txt", "stats.json", "summary.json", "timeseries.csv"],
        "{have:?}"
    );
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["files"].as_array().unwrap().len(), 3);
    // Plotting it draws no formation (the 3-D run has none) and records its figures.
    let (out, _) = ensemble_ok(&["plot", &d, "--quiet"]);
    assert!(!out.contains("formation") && !dir.join("formation.png").exists(), "{out}");
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    assert!(manifest["files"].as_array().unwrap().iter().any(|f| f == "phi_band.png"));
}

#[test]
fn merge_refuses_counts_that_no_shard_could_hold() {
    let base = tmpdir("merge-counts");
    let dirs: Vec<String> =
        (0..2).map(|k| base.join(format!("s{k}")).display().to_string()).collect();
    for (k, d) in dirs.iter().enumerate() {
        let mut args = QUICK.to_vec();
        let spec = format!("{k}/2");
        args.extend(["--quiet", "--shard", &spec, "--out", d]);
        ensemble_ok(&args);
    }
    let file = Path::new(&dirs[1]).join("shard.json");
    let mut j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
    j["stats"]["converged"][0] = 5000.into();
    std::fs::write(&file, j.to_string()).unwrap();
    let out = base.join("merged").display().to_string();
    let err = bad_input(&["merge", &out, &dirs[0], &dirs[1]], "converged[0]");
    assert!(err.contains("s1/shard.json"), "{err}");
    // An index beyond the split is a clean error, not a panic.
    j["stats"]["converged"][0] = 0.into();
    j["shard"]["spec"]["index"] = 5.into();
    std::fs::write(&file, j.to_string()).unwrap();
    bad_input(&["merge", &out, &dirs[0], &dirs[1]], "shard 5/2");
}

#[test]
fn resume_counts_a_cell_done_only_with_all_its_rows_and_refuses_a_torn_file_first() {
    let sweep = [
        "sweep",
        "--paths",
        "16",
        "--graph",
        "star,circle",
        "--init",
        "gaussian:0.5",
        "--dt",
        "0.05",
        "--t-end",
        "5",
        "--backend",
        "cpu",
    ];
    let whole = tmp_absent("sw-whole");
    let cut = tmp_absent("sw-cut");
    for d in [&whole, &cut] {
        let mut a = sweep.to_vec();
        let d = d.display().to_string();
        a.extend(["--quiet", "--out", &d]);
        ensemble_ok(&a);
    }
    // Cut at a line boundary inside cell 1: its first ε row only.
    let text = std::fs::read_to_string(cut.join("sweep.csv")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 1 + 2 * 3);
    std::fs::write(cut.join("sweep.csv"), lines[..5].join("\n") + "\n").unwrap();
    let mut a = sweep.to_vec();
    let d = cut.display().to_string();
    a.extend(["--quiet", "--resume", "--out", &d]);
    let (out, _) = ensemble_ok(&a);
    assert!(out.contains("1 run now, 1 already done"), "{out}");
    let rows = |p: &Path| -> Vec<String> {
        std::fs::read_to_string(p.join("sweep.csv"))
            .unwrap()
            .lines()
            .map(|l| l.rsplit_once(',').unwrap().0.to_string())
            .collect()
    };
    assert_eq!(rows(&whole), rows(&cut));
    // A line cut in the middle is reported before the pilot run's cost estimate.
    let text = std::fs::read_to_string(cut.join("sweep.csv")).unwrap();
    std::fs::write(cut.join("sweep.csv"), &text[..text.len() - 7]).unwrap();
    let mut a = sweep.to_vec();
    a.extend(["--resume", "--out", &d]);
    let err = bad_input(&a, "incomplete");
    assert!(!err.contains("path-steps"), "the cost line came first: {err}");
}

#[test]
fn an_unwritable_out_directory_is_refused_before_any_path_runs() {
    let huge = ["--paths", "100000000", "--backend", "cpu", "--quiet"];
    let mut dirs = Vec::new();
    // /proc refuses new files even to root; a 0555 directory does for other users.
    if Path::new("/proc/self").exists() {
        dirs.push(std::path::PathBuf::from("/proc"));
    }
    #[cfg(unix)]
    let ro = tmpdir("read-only");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        // SAFETY: geteuid has no preconditions.
        if unsafe { libc::geteuid() } != 0 {
            std::fs::set_permissions(&*ro, std::fs::Permissions::from_mode(0o555)).unwrap();
            dirs.push(ro.to_path_buf());
        }
    }
    if dirs.is_empty() {
        println!("no unwritable directory to try on this system");
    }
    for dir in dirs {
        let d = dir.display().to_string();
        let started = std::time::Instant::now();
        let mut a = huge.to_vec();
        a.extend(["--out", &d]);
        bad_input(&a, "not writable");
        assert!(started.elapsed().as_secs() < 20, "it ran before refusing");
        bad_input(
            &["sweep", "--paths", "1000000", "--c1", "0.1,0.2", "--quiet", "--out", &d],
            "not writable",
        );
        bad_input(&["figure", "paper-star", "--quiet", "--out", &d], "not writable");
    }
}

#[test]
#[cfg(unix)]
fn interrupted_and_killed_runs_leave_no_temporaries_behind() {
    let dir = tmpdir("temps");
    // A killed run's temporary (no such process: pid 4194305 exceeds Linux's pid_max)
    // and a live one (this test's own process).
    let dead = dir.join(".paths.csv.4194305.tmp");
    let alive = dir.join(format!(".paths.csv.{}.tmp", std::process::id()));
    std::fs::write(&dead, "x").unwrap();
    std::fs::write(&alive, "x").unwrap();
    // SIGINT before the first batch finishes: nothing written, no temporary left.
    let d = dir.display().to_string();
    let o = ensemble_interrupted_after(
        &[
            "--paths",
            "100000",
            "--batch",
            "100000",
            "--backend",
            "cpu",
            "--quiet",
            "--save-paths",
            "--out",
            &d,
        ],
        1500,
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("nothing was written"), "{err}");
    let have = names(&dir);
    assert_eq!(have, [alive.file_name().unwrap().to_string_lossy().into_owned()], "{have:?}");
}

#[test]
fn graph_file_errors_name_their_line_and_the_components() {
    let dir = tmpdir("graphs");
    let cases = [
        ("self.edges", "0 1\n1 1\n1 2\n", "line 2: edge 1 = (1, 1) is a self-loop"),
        ("dup.edges", "# a comment\n0 1\n1 2\n\n2 1\n", "line 5: edge 2 = (2, 1) repeats edge 1"),
        ("disc.edges", "0 1\n2 3\n3 4\n", "disconnected: 2 components, {0, 1}, {2, 3, 4}"),
    ];
    for (name, text, needle) in cases {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        let g = format!("file:{}", p.display());
        let err = bad_input(
            &["--graph", &g, "--targets", "random", "--init", "gaussian", "--quiet"],
            needle,
        );
        assert!(!err.contains("line 0"), "{err}");
    }
}

#[test]
fn messages_and_exit_codes() {
    let dir = tmpdir("msgs");
    let file = dir.join("a-file");
    std::fs::write(&file, "x").unwrap();
    let f = file.display().to_string();
    // --out naming a regular file is bad input.
    bad_input(&["--paths", "5", "--out", &f], "not a directory");
    bad_input(&["sweep", "--c1", "0.1,0.2", "--out", &f], "not a directory");
    // An OS error is said once.
    let err = bad_input(&["--scenario", "/no/such/file.toml"], "No such file or directory");
    assert_eq!(err.matches("No such file or directory").count(), 1, "{err}");
    // Thresholds: distinct and positive, named as given.
    bad_input(&["--eps", "0.1,0.1"], "0.1 is given twice");
    let err = bad_input(&["--eps", "0"], "0 is not a finite positive number");
    assert!(!err.contains("[0.0]"), "{err}");
    // An empty item, a word and an overflow are named as such, in run and sweep alike.
    for sub in [&["run"][..], &["sweep", "--c1", "0.1,0.2", "--out", &f]] {
        bad_input(
            &[sub, &["--eps", "0.1,"]].concat(),
            "an empty threshold (two commas in a row, or one at either end)",
        );
        bad_input(&[sub, &["--eps", "0.1,,0.01"]].concat(), "an empty threshold");
        bad_input(
            &[sub, &["--eps", "0.1,ten"]].concat(),
            "'ten' is not a number (allowed: a comma-separated list",
        );
        bad_input(&[sub, &["--eps", "1e400"]].concat(), "'1e400' is not a finite number");
    }
    // An empty shard is allowed, with a notice.
    let out = dir.join("empty-shard").display().to_string();
    let mut a = QUICK.to_vec();
    a.extend(["--shard", "0/1000", "--out", &out]);
    let (_, err) = ensemble_ok(&a);
    assert!(err.contains("holds no paths"), "{err}");
}

#[test]
fn a_negative_value_reaches_the_options_own_check_in_every_subcommand() {
    let dir = tmpdir("negative");
    let out = dir.join("out");
    let o = out.display().to_string();
    // Lists, ranges and infinities that start with `-` are the option's values, not
    // unknown arguments, before and after a subcommand and in a sweep handed to Slurm.
    bad_input(&["--eps", "-0.1,0.01"], "invalid --eps: -0.1 is not a finite positive number");
    bad_input(
        &["run", "--eps", "-0.1,0.01"],
        "invalid --eps: -0.1 is not a finite positive number",
    );
    bad_input(&["run", "--c1", "-inf"], "invalid --c1: -inf");
    bad_input(&["verify", "--c2", "-.5"], "invalid --c2: -0.5");
    // verify's own thresholds, refused before its run (which would have passed or failed
    // every comparison): no scenario line is printed.
    for (args, needle) in [
        (["verify", "--tolerance", "-1"], "invalid --tolerance: -1"),
        (["verify", "--tolerance", "nan"], "invalid --tolerance: NaN"),
        (["verify", "--ks-alpha", "2"], "invalid --ks-alpha: 2 (allowed: a level in (0, 1)"),
        (["verify", "--ks-alpha", "0"], "invalid --ks-alpha: 0"),
    ] {
        bad_input(&args, needle);
        assert!(!text(&ensemble(&args)).0.contains("scenario:"), "{args:?} ran");
    }
    bad_input(&["figure", "paper-circle", "--dt", "-3", "--out", &o], "invalid --dt: -3");
    bad_input(&["sweep", "--c2", "-1..1:3", "--out", &o], "invalid --c2: -1");
    bad_input(&["sweep", "--t-end", "-5,10", "--out", &o], "invalid --t-end: -5");
    bad_input(
        &["slurm", "--shards", "2", "--out", &o, "sweep", "--c1", "-1,2"],
        "invalid --c1: -1",
    );
    // An option without its value is still said to be one.
    bad_input(&["run", "--eps", "--paths", "10"], "a value is required for '--eps");
    assert!(!out.exists(), "a refused command wrote {}", out.display());
}

#[test]
fn counts_take_exponent_form_and_say_what_they_allow() {
    // 1e2 paths are 100 paths, in a run and in a sweep; the same seed in either form
    // gives the same summary.
    let mut a = QUICK.to_vec();
    a.extend(["--seed", "7"]);
    a[1] = "1e2";
    let (one, _) = ensemble_ok(&a);
    assert!(one.contains("paths: 100 of 100"), "{one}");
    let last = a.len() - 1;
    a[last] = "7e0";
    let (again, _) = ensemble_ok(&a);
    let body = |s: &str| s.lines().filter(|l| !l.contains("wall")).collect::<Vec<_>>().join("\n");
    assert_eq!(body(&one), body(&again));
    for (flag, value, problem) in [
        ("--paths", "1.5", "not a whole number"),
        ("--seed", "-1", "negative"),
        ("--checkpoints", "1e10", "too large"),
        ("--batch", "x", "not a number"),
    ] {
        let err =
            bad_input(&["run", flag, value], &format!("invalid value '{value}' for '{flag} "));
        // Each option's own range: a path count starts at 1 and ends at 2^32 − 1.
        let lo = if flag == "--paths" { "1 ..= 4294967295" } else { "0 ..= " };
        assert!(err.contains(&format!(": {problem} (allowed: a whole number {lo}")), "{err}");
    }
    // A scenario file takes the same forms (TOML reads 1e2 as a float) and says the same.
    let dir = tmpdir("whole-toml");
    let file = dir.join("s.toml");
    std::fs::write(&file, "paths = 1e2\nseed = 7.0\ncheckpoints = 2e1\ngraph_seed = 3e0\n")
        .unwrap();
    let (toml, _) = ensemble_ok(&["--scenario", file.to_str().unwrap(), "--dump-scenario"]);
    for line in ["paths = 100", "seed = 7", "checkpoints = 20", "graph_seed = 3"] {
        assert!(toml.lines().any(|l| l == line), "{line} not in {toml}");
    }
    for (text, problem) in [
        ("paths = 1.5", "not a whole number"),
        ("seed = 1\nagents = -5", "negative"),
        ("checkpoints = 1e10", "too large"),
    ] {
        std::fs::write(&file, text).unwrap();
        let line = text.lines().count();
        let lo = if text.starts_with("paths") { "1 ..= 4294967295" } else { "0 ..= " };
        let err = bad_input(
            &["--scenario", file.to_str().unwrap()],
            &format!("s.toml: line {line}: {problem} (allowed: a whole number {lo}"),
        );
        assert!(!err.contains("expected u"), "{err}");
    }
}

#[test]
fn a_value_the_library_parses_is_refused_naming_its_option_once() {
    let dir = tmpdir("spec-values");
    let out = dir.join("out");
    let o = out.display().to_string();
    // Clap names the option and the value; what follows is the library's problem and
    // what is allowed, not its whole message (which would say "invalid --graph" again).
    for (args, problem) in [
        (vec!["run", "--graph", "ring"], "unknown graph 'ring' (allowed: star, circle"),
        (
            vec!["run", "--targets", "polygon:-1"],
            "'-1' in 'polygon:-1' is not a positive finite number (allowed: paper, polygon",
        ),
        (
            vec!["run", "--init", "gauss"],
            "unknown initial condition 'gauss' (allowed: paper, gaussian",
        ),
        (vec!["run", "--schedule", "linear"], "unknown schedule 'linear' (allowed: exp"),
        (vec!["verify", "--scheme", "rk4"], "unknown scheme 'rk4' (allowed: em"),
        (
            vec!["run", "--shard", "3/2", "--out", &o],
            "K = 3 is not below M = 2 (allowed: K/M with 0 ≤ K < M",
        ),
        (vec!["run", "--shard", "3", "--out", &o], "no '/' between K and M in '3' (allowed: K/M"),
        (
            vec!["run", "--shard", "x/4", "--out", &o],
            "K 'x' is not a whole number below 2^32 (allowed: K/M",
        ),
        (
            vec!["sweep", "--init", "gauss", "--c1", "0.1,0.2", "--out", &o],
            "unknown initial condition 'gauss'",
        ),
        (
            vec!["sweep", "--shard", "2/2", "--c1", "0.1,0.2", "--out", &o],
            "K = 2 is not below M = 2",
        ),
    ] {
        // Each case's option and value come right after the subcommand.
        let (flag, value) = (args[1], args[2]);
        let err = bad_input(&args, &format!("invalid value '{value}' for '{flag} <"));
        assert!(
            err.contains(&format!(
                "'{value}' for '{flag} <{}>': {problem}",
                flag[2..].to_uppercase()
            )),
            "{err}"
        );
        assert_eq!(err.matches("invalid").count(), 1, "{err}");
    }
    assert!(!out.exists(), "a refused command wrote {}", out.display());
}

#[test]
fn every_subcommand_that_computes_takes_the_same_flags() {
    let dir = tmpdir("flags");
    let run = dir.join("run").display().to_string();
    let mut a = QUICK.to_vec();
    a.extend(["--quiet", "--out", &run]);
    ensemble_ok(&a);
    // --quiet everywhere; with it nothing but results and errors is printed.
    let (_, err) = ensemble_ok(&["plot", &run, "--quiet"]);
    assert!(err.is_empty(), "{err}");
    let sweep = dir.join("sweep").display().to_string();
    let (_, err) = ensemble_ok(&[
        "sweep",
        "--paths",
        "8",
        "--c1",
        "0.1,0.2",
        "--dt",
        "0.05",
        "--t-end",
        "5",
        "--checkpoints",
        "2",
        "--batch",
        "3",
        "--backend",
        "cpu",
        "--precision",
        "f64",
        "--quiet",
        "--out",
        &sweep,
    ]);
    assert!(err.is_empty(), "sweep --quiet printed: {err}");
    let csv = std::fs::read_to_string(Path::new(&sweep).join("sweep.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 2 * 3);
    let fig = dir.join("fig").display().to_string();
    let (_, err) = ensemble_ok(&[
        "figure",
        "paper-star",
        "--paths",
        "8",
        "--dt",
        "0.5",
        "--backend",
        "cpu",
        "--batch",
        "4",
        "--quiet",
        "--out",
        &fig,
    ]);
    assert!(err.is_empty(), "{err}");
    let (out, err) = ensemble_ok(&[
        "verify",
        "--paths",
        "16",
        "--init",
        "gaussian:0.05",
        "--c1",
        "0.1",
        "--t-end",
        "5",
        "--dt",
        "0.05",
        "--backend",
        "cpu",
        "--quiet",
    ]);
    assert!(out.contains("agreement: PASS") && out.contains("backend: cpu"), "{out}{err}");
    // The report names the backend that ran, not the GPU.
    assert!(
        out.contains("(cpu f32 vs the f64 reference)")
            && out.contains(" cpu f32 0.")
            && !out.contains("GPU"),
        "{out}"
    );
    assert!(err.is_empty(), "{err}");
    let merged = dir.join("merged").display().to_string();
    let s0 = dir.join("s0").display().to_string();
    let mut a = QUICK.to_vec();
    a.extend(["--quiet", "--shard", "0/1", "--out", &s0]);
    ensemble_ok(&a);
    let (out, err) = ensemble_ok(&["merge", &merged, &s0, "--quiet"]);
    assert!(out.contains("convergence") && err.is_empty(), "{out}{err}");
    // The sweep's plot-ε help says what it does.
    let (out, _) = ensemble_ok(&["sweep", "--help"]);
    assert!(!out.contains("when swept"), "{out}");
    for sub in ["sweep", "figure", "verify", "slurm"] {
        let (out, _) = ensemble_ok(&[sub, "--help"]);
        for flag in ["--backend", "--adapter", "--precision", "--batch", "--threads", "--quiet"] {
            assert!(out.contains(flag), "{sub} --help lacks {flag}");
        }
    }
}

#[test]
#[cfg(not(feature = "gpu"))]
fn a_cpu_only_build_refuses_the_gpu_clearly() {
    for args in [["--backend", "gpu", "--paths", "5"], ["--adapter", "any", "--paths", "5"]] {
        bad_input(&args, "without the `gpu` feature");
    }
    let (out, _) = ensemble_ok(&["adapters"]);
    assert!(out.contains("without the `gpu` feature"), "{out}");
    // auto falls back to the CPU with its notice.
    let mut a = QUICK.to_vec();
    a.retain(|x| *x != "--backend" && *x != "cpu");
    let (out, err) = ensemble_ok(&a);
    assert!(out.contains("backend: cpu") && err.contains("running on the CPU"), "{out}{err}");
}

/// Requires the bad-input exit and `needle` from a run, a sweep (`sweep_args` after
/// `sweep`), `verify` and a `slurm` run job, each given `opts`, and that none of them
/// created `dir`, their `--out`.
fn refused_before_anything_is_written(
    dir: &Path,
    sweep_args: &[&str],
    opts: &[&str],
    needle: &str,
) {
    let d = dir.display().to_string();
    let sweep: Vec<&str> = std::iter::once("sweep").chain(sweep_args.iter().copied()).collect();
    for sub in [&[][..], &sweep[..], &["verify"][..]] {
        let mut args = sub.to_vec();
        args.extend(opts);
        if sub.first() != Some(&"verify") {
            args.extend(["--out", &d]);
        }
        bad_input(&args, needle);
        assert!(!dir.exists(), "{args:?} created --out");
    }
    let mut args = vec!["slurm", "--shards", "2", "--out", &d];
    args.extend(opts);
    bad_input(&args, needle);
    assert!(!dir.exists(), "{args:?} wrote scripts");
}

#[test]
fn engine_options_the_backend_would_not_use_are_refused_before_anything_is_written() {
    let dir = tmp_absent("engine-flags");
    let quick = &QUICK[..10];
    for (flags, needle) in [
        (
            &["--backend", "cpu", "--adapter", "llvm"][..],
            "invalid --adapter: 'llvm' with --backend cpu",
        ),
        (&["--backend", "reference", "--adapter", "llvm"][..], "with --backend reference"),
        (
            &["--backend", "gpu", "--precision", "f64"][..],
            "invalid --precision: f64 with --backend gpu",
        ),
        (&["--adapter", "llvm", "--precision", "f64"][..], "f64 with --adapter"),
        (
            &["--backend", "reference", "--precision", "f32"][..],
            "invalid --precision: f32 with --backend reference",
        ),
    ] {
        let opts: Vec<&str> = quick.iter().chain(flags).copied().collect();
        refused_before_anything_is_written(&dir, &["--c1", "0.1,0.2"], &opts, needle);
    }
    // f64 is the CPU's: auto runs it there, without looking for a GPU (no fallback notice).
    let mut args = quick.to_vec();
    args.extend(["--precision", "f64"]);
    let (out, err) = ensemble_ok(&args);
    assert!(out.contains("backend: cpu (f64,") && !err.contains("no hardware GPU"), "{out}{err}");
}

/// Constants finite in `f64` but not in the `f32` kernels are refused by every command
/// that would run them there, naming the option, before anything is written (c2 = 1e39
/// made σ(0) = c1·exp(−∞·0) NaN, so every path failed, and the log schedule's c2·t past
/// `f32` made σ 0); `--precision f64` and the reference run them.
#[test]
fn constants_beyond_f32_are_refused_before_anything_is_written_and_f64_runs_them() {
    let dir = tmp_absent("beyond-f32");
    let d = dir.display().to_string();
    let quick = ["--paths", "16", "--dt", "0.05"];
    // The options, the backend (before `sweep` in a slurm sweep job) and the message.
    #[cfg_attr(not(feature = "gpu"), allow(unused_mut))]
    let mut cases: Vec<(Vec<&str>, Vec<&str>, &str)> = vec![
        (vec!["--c2", "1e39", "--t-end", "1"], vec![], "invalid --c2: 1e39 does not fit in single precision (allowed: c2 < 3.4028235e38"),
        (vec!["--c1", "1e39", "--t-end", "1"], vec![], "invalid --c1: 1e39 does not fit"),
        (vec!["--schedule", "log", "--c2", "1e38", "--t-end", "10"], vec![], "invalid --c2: c2·T = 1e39 does not fit"),
        (vec!["--t-end", "1e39", "--dt", "1e30"], vec![], "invalid --t-end: 1e39 does not fit"),
        (vec!["--t-end", "2e39", "--dt", "1e39"], vec![], "invalid --dt: 1e39 does not fit"),
        (
            vec!["--init", "gaussian:1e36", "--t-end", "1"],
            vec![],
            "invalid --init: gaussian σ = 1e36 gives a mean Φ(a(0)) of 8e72, which does not fit",
        ),
        (vec!["--targets", "polygon:1e19", "--t-end", "1"], vec![], "invalid --init: Φ(a(0)) = 5e38 does not fit"),
        (
            vec!["--targets", "polygon:1e20", "--init", "gaussian:1", "--t-end", "1"],
            vec![],
            "invalid --targets: the target edge 0 = (0, 1) is 1.18e20 long: its square does not fit",
        ),
        (vec!["--eps", "0.1,1e-50", "--t-end", "1"], vec![], "invalid --eps: 1e-50 is below single precision's smallest normal number"),
    ];
    #[cfg(feature = "gpu")]
    cases.push((
        vec!["--c2", "1e39", "--t-end", "1"],
        vec!["--backend", "gpu"],
        "invalid --c2: 1e39 does not fit",
    ));
    for (flags, backend, needle) in &cases {
        // The last --dt given wins nowhere: quick's is left out where the case has its own.
        let quick = if flags.contains(&"--dt") { &quick[..2] } else { &quick[..] };
        let opts: Vec<&str> = quick.iter().chain(flags).chain(backend).copied().collect();
        refused_before_anything_is_written(&dir, &[], &opts, needle);
        let mut sweep_job = vec!["slurm", "--shards", "1", "--out", &d];
        sweep_job.extend(backend);
        sweep_job.push("sweep");
        sweep_job.extend(quick);
        sweep_job.extend(flags);
        bad_input(&sweep_job, needle);
        assert!(!dir.exists(), "{sweep_job:?} wrote scripts");
    }
    // A sweep refuses before its first cell runs, whichever cell cannot.
    bad_input(
        &[
            "sweep",
            "--out",
            &d,
            "--paths",
            "16",
            "--dt",
            "0.05",
            "--t-end",
            "1",
            "--c2",
            "1e-3,1e39",
        ],
        "invalid --c2: 1e39",
    );
    assert!(!dir.exists());
    bad_input(
        &[
            "sweep",
            "--out",
            &d,
            "--paths",
            "16",
            "--dt",
            "0.05",
            "--t-end",
            "1",
            "--init",
            "gaussian",
            "--init-spread",
            "0.1,1e36",
        ],
        "invalid --init: gaussian σ = 1e36",
    );
    assert!(!dir.exists());
    // In f64 the same c2 cools the noise to 0 after the first step, and no path fails; nor
    // does one from a(0) with Φ past f32, nor one among target edges whose squares are.
    for engine in [&["--precision", "f64"][..], &["--backend", "reference"][..]] {
        for model in [
            &["--c2", "1e39"][..],
            &["--init", "gaussian:1e36"],
            &["--targets", "polygon:1e20", "--init", "gaussian:1"],
        ] {
            let mut args = vec!["--t-end", "1"];
            args.extend(model);
            args.extend(quick);
            args.extend(engine);
            let (out, _) = ensemble_ok(&args);
            assert!(out.contains("paths: 16 of 16, 0 failed"), "{args:?}: {out}");
        }
    }
    // A gaussian a(0) whose mean Φ fits (σ = 4.6e18: 8σ² = 1.7e38) runs, and the f32 kernel
    // fails the paths of its tail whose Φ = σ²·χ²₈ does not fit, as many as
    // P(χ²₈ > x) = e^(−x/2)·Σ_{k<4} (x/2)^k/k! says (within 4 standard deviations). The
    // kernel tests Φ after each step; at dt = 5e-4 the first step shrinks it by under 0.4%.
    let sigma = 4.6e18f64;
    let half_x = f64::from(f32::MAX) / (sigma * sigma) / 2.0;
    let tail = (-half_x).exp() * (1.0 + half_x + half_x.powi(2) / 2.0 + half_x.powi(3) / 6.0);
    let (out, _) = ensemble_ok(&[
        "--init",
        "gaussian:4.6e18",
        "--t-end",
        "0.01",
        "--dt",
        "5e-4",
        "--paths",
        "2000",
        "--backend",
        "cpu",
    ]);
    let failed: f64 = out
        .split("paths: 2000 of 2000, ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{out}"));
    let (mean, sd) = (2000.0 * tail, (2000.0 * tail * (1.0 - tail)).sqrt());
    assert!(
        (failed - mean).abs() < 4.0 * sd,
        "{failed} failed, expected {mean:.1} ± {sd:.1}: {out}"
    );
}

#[test]
fn a_horizon_between_two_steps_is_told_and_short_runs_take_the_default_checkpoints() {
    // T = 1 at dt = 0.3: 3 steps, to T = 0.9, said once (and not under --quiet); the
    // default 100 checkpoints on a 3-step run are every step.
    let args = ["--paths", "4", "--t-end", "1", "--dt", "0.3", "--backend", "cpu"];
    let (out, err) = ensemble_ok(&args);
    assert!(
        err.contains("note: T = 1 is 3.33 steps of dt = 0.3; the run takes the nearest whole number, 3 steps, and ends at T = 0.9"),
        "{err}"
    );
    assert!(out.contains(", T = 0.9, dt = 0.3,") && out.contains("3 steps each"), "{out}");
    let (_, err) = ensemble_ok(&[&args[..], &["--quiet"]].concat());
    assert!(err.is_empty(), "{err}");
    let (toml, _) = ensemble_ok(&[&args[..], &["--dump-scenario", "--quiet"]].concat());
    assert!(toml.contains("checkpoints = 3\n"), "{toml}");
    // So does slurm, whose tasks run the same 3 steps; its --quiet leaves only what it wrote.
    let d = tmp_absent("slurm-horizon");
    let d = d.display().to_string();
    let slurm = [&["slurm", "--shards", "2", "--out", &d][..], &args[..]].concat();
    let (out, err) = ensemble_ok(&slurm);
    assert!(
        err.contains("the run takes the nearest whole number, 3 steps")
            && out.starts_with("wrote "),
        "{out}{err}"
    );
    let (out, err) = ensemble_ok(&[&slurm[..], &["--quiet"]].concat());
    assert!(
        err.is_empty() && out.starts_with("wrote ") && out.contains("submit with:"),
        "{out}{err}"
    );
    // And figure, whose T is the paper's 5000.
    let fig = tmp_absent("figure-horizon");
    let (_, err) = ensemble_ok(&[
        "figure",
        "paper-star",
        "--dt",
        "0.3",
        "--paths",
        "2",
        "--backend",
        "cpu",
        "--out",
        &fig.display().to_string(),
    ]);
    assert!(
        err.contains("note: T = 5000 is 16666.67 steps of dt = 0.3;")
            && err.contains("16667 steps, and ends at T = 5000.1"),
        "{err}"
    );
    // A whole number of steps says nothing.
    let (_, err) =
        ensemble_ok(&["--paths", "4", "--t-end", "0.9", "--dt", "0.3", "--backend", "cpu"]);
    assert!(!err.contains("steps of dt"), "{err}");
    // An explicit 0 is still refused.
    bad_input(&["--paths", "4", "--checkpoints", "0"], "invalid --checkpoints: 0");
}

/// A step too long for the target formation to hold (dt·λ_max ≥ 2 for the drift
/// linearized at the targets) is told before the run (not under --quiet), on run and
/// sweep alike, and it is what it says: from next to the targets, without noise, paths
/// at that step leave them while paths at half the step stay. The paper's examples at
/// their step say nothing.
#[test]
fn a_step_too_long_for_the_targets_is_told_and_its_paths_leave_them() {
    let near = NEAR_STAR;
    let run = |dt: &str, extra: &[&str]| {
        ensemble_ok(
            &[&near[..], &["--t-end", "20", "--dt", dt, "--backend", "cpu"], extra].concat(),
        )
    };
    // This star's λ_max is 25.2 (2/λ_max = 0.0794).
    let (out, err) = run("0.1", &[]);
    assert!(
        err.contains("note: dt = 0.1 is too long for the target formation to hold")
            && err.contains("λ_max = 25.2, and with dt·λ_max = 2.52 ≥ 2")
            && err.contains("steps below 2/λ_max = 0.0794 can"),
        "{err}"
    );
    assert!(out.contains("ε = 0.1             0 paths"), "{out}");
    let (out, err) = run("0.05", &[]);
    assert!(!err.contains("too long"), "{err}");
    assert!(out.contains("ε = 0.1             8 paths"), "{out}");
    // --quiet prints no notice, but the summary says it and summary.json records it.
    let (dir, stable) = (tmp_absent("step-summary"), tmp_absent("step-summary-stable"));
    let (out, err) = run("0.1", &["--quiet", "--out", &dir.display().to_string()]);
    assert!(err.is_empty(), "{err}");
    assert!(out.contains("note: dt = 0.1 is too long for the target formation to hold"), "{out}");
    let recorded = |dir: &std::path::Path| -> serde_json::Value {
        let s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap())
                .unwrap();
        s["unstable_step"].clone()
    };
    let u = recorded(&dir);
    assert_eq!(u["dt"], 0.1);
    let (lambda, product, below) = (
        u["lambda_max"].as_f64().unwrap(),
        u["dt_lambda_max"].as_f64().unwrap(),
        u["stable_below"].as_f64().unwrap(),
    );
    assert!(
        (lambda - 25.2).abs() < 0.05
            && (product - 0.1 * lambda).abs() < 1e-12
            && (below - 2.0 / lambda).abs() < 1e-12,
        "{u}"
    );
    let (out, _) = run("0.05", &["--quiet", "--out", &stable.display().to_string()]);
    assert!(!out.contains("too long"), "{out}");
    assert!(recorded(&stable).is_null());
    // Every path of that run left the targets and failed, so its summary.json has null
    // quantiles: `--resume` reads it back as the complete run it is.
    let (again, _) = run("0.1", &["--quiet", "--out", &dir.display().to_string(), "--resume"]);
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    assert!(
        s["final_phi"]["q50"].is_null() && s["collisions"]["fraction"].is_null(),
        "{}",
        s["collisions"]
    );
    assert!(
        again.contains("paths: 8 of 8, 8 failed")
            && again.contains("final Φ: none (no path finished without failing)")
            && !again.contains("NaN"),
        "{again}"
    );
    // The figures drawn from the run say it in their caption (from summary.json).
    for (d, unstable) in [(&dir, true), (&stable, false)] {
        ensemble_ok(&["plot", &d.display().to_string(), "--format", "svg", "--quiet"]);
        let svg = std::fs::read_to_string(d.join("phi_band.svg")).unwrap();
        assert_eq!(
            svg.contains("; dt too long for the targets (2/λ_max = 0.0794)"),
            unstable,
            "{svg}"
        );
    }
    let fig = tmp_absent("step-figure");
    ensemble_ok(&[
        "figure",
        "paper-star",
        "--dt",
        "1",
        "--paths",
        "2",
        "--backend",
        "cpu",
        "--format",
        "svg",
        "--quiet",
        "--out",
        &fig.display().to_string(),
    ]);
    let svg = std::fs::read_to_string(fig.join("paper-star.svg")).unwrap();
    assert!(svg.contains("; dt too long for the targets (2/λ_max = 0.667)"), "{svg}");
    // verify's report says it too, --quiet or not: the paths it compares left the targets.
    let o = ensemble(
        &[
            &["verify"][..],
            &near[..],
            &["--t-end", "2", "--dt", "0.1", "--backend", "cpu", "--quiet"],
        ]
        .concat(),
    );
    let (out, err) = text(&o);
    assert!(
        out.contains("note: dt = 0.1 is too long for the target formation to hold"),
        "{out}{err}"
    );
    // Longer, f32 overflows where f64 does not: no final Φ of the engine to test.
    let o = ensemble(
        &[
            &["verify"][..],
            &near[..],
            &["--t-end", "20", "--dt", "0.1", "--backend", "cpu", "--quiet"],
        ]
        .concat(),
    );
    let (out, err) = text(&o);
    assert!(
        out.contains("final Φ: Kolmogorov–Smirnov not computed (0 cpu f32 and 8 reference paths finished without failing)")
            && out.contains("FAIL: 8 path(s) failed on one side only")
            && out.contains(
                "relative deviation of Φ per path (cpu f32 vs the f64 reference): none compared (no path finished without failing on both)"
            )
            && !out.contains("NaN")
            && o.status.code() == Some(1),
        "{out}{err}"
    );
    let o = ensemble(
        &[
            &["verify"][..],
            &near[..],
            &["--t-end", "2", "--dt", "0.05", "--backend", "cpu", "--quiet"],
        ]
        .concat(),
    );
    assert!(o.status.success() && !text(&o).0.contains("too long"), "{:?}", text(&o));
    // A sweep names its cells whose step is too long.
    let dir = tmp_absent("step-note");
    let (_, err) = ensemble_ok(
        &[
            &["sweep"][..],
            &near[..],
            &[
                "--t-end",
                "1",
                "--dt",
                "0.05,0.1",
                "--backend",
                "cpu",
                "--out",
                &dir.display().to_string(),
            ],
        ]
        .concat(),
    );
    assert!(
        err.contains("note: in 1 of 2 cells dt is too long for the target formation to hold")
            && err.contains("cell 1 (dt = 0.1, 2/λ_max = 0.0794)"),
        "{err}"
    );
    // sweep.csv records it per cell.
    let csv = std::fs::read_to_string(dir.join("sweep.csv")).unwrap();
    let col = formation_ensemble::sweep::SWEEP_COLUMNS
        .split(',')
        .position(|c| c == "unstable_step")
        .unwrap();
    let flags: Vec<(&str, &str)> = csv
        .lines()
        .skip(1)
        .map(|r| (r.split(',').next().unwrap(), r.split(',').nth(col).unwrap()))
        .collect();
    assert_eq!(
        flags,
        [
            ("0", "false"),
            ("0", "false"),
            ("0", "false"),
            ("1", "true"),
            ("1", "true"),
            ("1", "true")
        ],
        "{csv}"
    );
    // and its plot's caption says it.
    let svg = std::fs::read_to_string(dir.join("sweep_plot.svg")).unwrap();
    assert!(
        svg.contains(
            "common random numbers across cells; 1 of 2 cells: dt too long for the targets"
        ),
        "{svg}"
    );
    // The paper's examples at their dt = 0.05 are well within the limit.
    for preset in ["paper-star", "paper-circle"] {
        let (_, err) =
            ensemble_ok(&["--preset", preset, "--paths", "2", "--t-end", "1", "--backend", "cpu"]);
        assert!(!err.contains("too long"), "{preset}: {err}");
    }
}

/// A checkpoint that every path failed before counts no path in `timeseries.csv`: its
/// quantiles, mean and fractions below ε are empty (undefined), not 0; the checkpoints
/// before have them all.
#[test]
fn a_checkpoint_no_path_reached_has_empty_cells_in_timeseries_csv() {
    let dir = tmp_absent("all-failed-timeseries");
    // The 40-agent star's step limit is 0.0794: at dt 0.2 every path overflows within T.
    let out = dir.display().to_string();
    ensemble_ok(
        &[
            &NEAR_STAR[..],
            &["--t-end", "100", "--dt", "0.2", "--backend", "cpu", "--quiet", "--out", &out],
        ]
        .concat(),
    );
    let csv = std::fs::read_to_string(dir.join("timeseries.csv")).unwrap();
    let rows: Vec<Vec<&str>> = csv.lines().skip(1).map(|l| l.split(',').collect()).collect();
    assert_eq!(rows[0][1], "8", "{csv}");
    assert!(rows[0][2..].iter().all(|f| !f.is_empty()), "{csv}");
    let last = rows.last().unwrap();
    assert_eq!((last[0], last[1]), ("100", "0"), "{csv}");
    assert_eq!(last.len(), 11, "{csv}");
    assert!(last[2..].iter().all(|f| f.is_empty()), "{csv}");
}

/// Targets that put both ends of an edge on one point are told (the formation is a
/// collision), before a run or a sweep, not under --quiet; targets apart say nothing.
#[test]
fn coincident_targets_of_an_edge_are_told() {
    let dir = tmpdir("coincident-targets");
    let (same, apart) = (dir.join("same.txt"), dir.join("apart.txt"));
    std::fs::write(&same, "0 0\n1 1\n1 1\n2 0\n").unwrap();
    std::fs::write(&apart, "0 0\n1 1\n2 1\n3 0\n").unwrap();
    let args = |file: &std::path::Path| {
        let t = format!("file:{}", file.display());
        [
            "--graph",
            "path",
            "--agents",
            "4",
            "--init",
            "gaussian:0.3",
            "--paths",
            "4",
            "--t-end",
            "1",
            "--backend",
            "cpu",
        ]
        .iter()
        .map(|s| s.to_string())
        .chain(["--targets".to_string(), t])
        .collect::<Vec<String>>()
    };
    let run = |file: &std::path::Path, extra: &[&str]| {
        let a = args(file);
        let mut v: Vec<&str> = extra.to_vec();
        v.extend(a.iter().map(String::as_str));
        ensemble_ok(&v)
    };
    let (_, err) = run(&same, &[]);
    assert!(err.contains("note: the targets of edge 1 = (1, 2) coincide: at the target formation those agents collide"), "{err}");
    let (_, err) = run(
        &same,
        &["sweep", "--c1", "0.1,0.2", "--out", &dir.join("sweep").display().to_string()],
    );
    assert!(err.contains("note: the targets of edge 1 = (1, 2) coincide"), "{err}");
    let slurm = dir.join("slurm").display().to_string();
    let job = dir.join("slurm-run").display().to_string();
    let (_, err) = run(&same, &["slurm", "--shards", "2", "--out", &job]);
    assert!(err.contains("note: the targets of edge 1 = (1, 2) coincide"), "{err}");
    let sweep_args: Vec<String> =
        args(&same).into_iter().filter(|a| a != "--backend" && a != "cpu").collect();
    let (_, err) = ensemble_ok(
        &[
            &["slurm", "--shards", "2", "--out", &slurm, "sweep", "--c1", "0.1,0.2"][..],
            &sweep_args.iter().map(String::as_str).collect::<Vec<_>>(),
        ]
        .concat(),
    );
    assert!(err.contains("note: the targets of edge 1 = (1, 2) coincide"), "{err}");
    let o = ensemble(
        &[&["verify"][..], &args(&same).iter().map(String::as_str).collect::<Vec<_>>()].concat(),
    );
    assert!(text(&o).1.contains("note: the targets of edge 1 = (1, 2) coincide"), "{:?}", text(&o));
    let (_, err) = run(&same, &["--quiet"]);
    assert!(!err.contains("coincide"), "{err}");
    let (_, err) = run(&apart, &[]);
    assert!(!err.contains("coincide"), "{err}");
}

/// An a(0) that puts the agents of an edge at one point is told before the run (u_ij and
/// λ_ij are 0 there); with every agent at one point no path moves, so every path's final
/// Φ is Φ(a(0)), the note's.
#[test]
fn agents_of_an_edge_at_one_point_in_a0_are_told() {
    let dir = tmpdir("coincident-start");
    let (one, apart) = (dir.join("one.txt"), dir.join("apart.txt"));
    // The paper's targets have centroid 0, so a(0) all at the origin needs no --recentre.
    std::fs::write(&one, "0 0\n0 0\n0 0\n0 0\n0 0\n").unwrap();
    std::fs::write(&apart, "0 0\n1 0\n0 1\n-1 0\n0 -1\n").unwrap();
    let init = |f: &std::path::Path| format!("file:{}", f.display());
    let out = dir.join("run");
    let (one_init, apart_init) = (init(&one), init(&apart));
    let common = ["--paths", "16", "--t-end", "2", "--backend", "cpu"];
    let (_, err) = ensemble_ok(
        &[&common[..], &["--init", &one_init, "--out", &out.display().to_string()]].concat(),
    );
    assert!(err.contains("note: a(0) puts every agent at one point"), "{err}");
    let phi0 = {
        // Φ(0) = Σ|b_i|² for a(0) = 0.
        let start =
            err.find("every path stays at Φ = ").unwrap() + "every path stays at Φ = ".len();
        err[start..].split_whitespace().next().unwrap().parse::<f64>().unwrap()
    };
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    for q in ["min", "max"] {
        let v = s["final_phi"][q].as_f64().unwrap();
        assert!((v - phi0).abs() <= 1e-6 * phi0, "final Φ {q} {v} against the note's {phi0}");
    }
    let (_, err) = ensemble_ok(
        &[
            &["sweep", "--c1", "0.1,0.2", "--out", &dir.join("sweep").display().to_string()][..],
            &common,
            &["--init", &one_init],
        ]
        .concat(),
    );
    assert!(err.contains("note: a(0) puts every agent at one point"), "{err}");
    let (_, err) = ensemble_ok(
        &[
            &["slurm", "--shards", "2", "--out", &dir.join("slurm").display().to_string()][..],
            &common,
            &["--init", &one_init],
        ]
        .concat(),
    );
    assert!(err.contains("note: a(0) puts every agent at one point"), "{err}");
    let o = ensemble(&[&["verify"][..], &common, &["--init", &one_init]].concat());
    assert!(text(&o).1.contains("note: a(0) puts every agent at one point"), "{:?}", text(&o));
    let (_, err) = ensemble_ok(&[&common[..], &["--init", &one_init, "--quiet"]].concat());
    assert!(!err.contains("one point"), "{err}");
    let (_, err) = ensemble_ok(&[&common[..], &["--init", &apart_init]].concat());
    assert!(!err.contains("one point"), "{err}");
}

/// An a(0) whose agents of an edge are apart in f64 but one point in f32 is told on the
/// f32 backends, which start them there (the run's shortest edge is 0), and not on the f64
/// ones, which keep them apart.
#[test]
fn agents_that_f32_puts_at_one_point_are_told_on_the_f32_backends() {
    let dir = tmpdir("f32-coincident-start");
    let file = dir.join("a0.txt");
    // Agents 1 and 2 are 1e-8 apart: f64 tells them apart, f32 (spacing 6e-8 here) does not.
    std::fs::write(&file, "0 0\n1 0\n1.00000001 0\n0 1\n0.5 0.5\n").unwrap();
    let init = format!("file:{}", file.display());
    let common =
        ["--graph", "path", "--init", &init, "--recentre", "--paths", "16", "--t-end", "1"];
    const NOTE: &str =
        "note: a(0) puts both agents of edge 1 = (1, 2) closer than single precision tells apart";
    // The smallest and the largest of the paths' shortest edges.
    let shortest = |extra: &[&str]| {
        let out = dir.join(extra.join("-")).display().to_string();
        let (_, err) = ensemble_ok(&[&common[..], extra, &["--out", &out]].concat());
        let s: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(Path::new(&out).join("summary.json")).unwrap(),
        )
        .unwrap();
        let q = |k: usize| s["collisions"]["min_edge_length"][k].as_f64().unwrap();
        (err, q(0), q(4))
    };
    let (err, _, f32_max) = shortest(&["--backend", "cpu"]);
    assert!(err.contains(NOTE), "{err}");
    assert_eq!(f32_max, 0.0, "every f32 path starts edge 1 at length 0");
    for f64_args in [&["--backend", "cpu", "--precision", "f64"][..], &["--backend", "reference"]] {
        let (err, f64_min, _) = shortest(f64_args);
        assert!(!err.contains("single precision"), "{f64_args:?}: {err}");
        assert!(f64_min > 0.0, "{f64_args:?}: every f64 path's edge 1 starts 1e-8 long");
    }
    let (_, err) = ensemble_ok(&[&common[..], &["--backend", "cpu", "--quiet"]].concat());
    assert!(!err.contains("single precision"), "{err}");
    let sweep = dir.join("sweep").display().to_string();
    let (_, err) = ensemble_ok(
        &[&["sweep", "--c1", "0.1,0.2", "--backend", "cpu", "--out", &sweep][..], &common].concat(),
    );
    assert!(err.contains(NOTE), "{err}");
    let slurm = dir.join("slurm").display().to_string();
    let (_, err) = ensemble_ok(
        &[&["slurm", "--shards", "2", "--backend", "cpu", "--out", &slurm][..], &common].concat(),
    );
    assert!(err.contains(NOTE), "{err}");
    let slurm_sweep = dir.join("slurm-sweep").display().to_string();
    let (_, err) = ensemble_ok(
        &[
            &[
                "slurm",
                "--shards",
                "2",
                "--backend",
                "cpu",
                "--out",
                &slurm_sweep,
                "sweep",
                "--c1",
                "0.1,0.2",
            ][..],
            &common,
        ]
        .concat(),
    );
    assert!(err.contains(NOTE), "{err}");
    let o = ensemble(&[&["verify", "--backend", "cpu"][..], &common].concat());
    assert!(text(&o).1.contains(NOTE), "{:?}", text(&o));
}

/// A stdout that cannot be written (`> FILE` on a full disk; /dev/full answers every
/// write with ENOSPC) fails the command, said once on stderr, after it wrote its files;
/// a stderr that cannot be written fails nothing.
#[cfg(target_os = "linux")]
#[test]
fn a_stdout_that_cannot_be_written_fails_the_command_after_its_files_a_stderr_nothing() {
    use std::process::{Command, Stdio};
    let dir = tmp_absent("full-stdout");
    let d = dir.display().to_string();
    let mut run = QUICK[2..].to_vec();
    run.extend(["--paths", "200", "--out", &d]);
    for args in [&run[..], &["--dump-scenario"][..]] {
        let full = std::fs::OpenOptions::new().write(true).open("/dev/full").unwrap();
        let o = Command::new(env!("CARGO_BIN_EXE_ensemble"))
            .args(args)
            .stdout(Stdio::from(full))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {err}");
        assert_eq!(
            err.matches("cannot write to stdout: No space left on device").count(),
            1,
            "said once: {err}"
        );
        assert!(err.contains("the results printed to stdout are incomplete"), "{err}");
    }
    assert!(dir.join("summary.json").exists() && dir.join("stats.json").exists());
    // A stderr that cannot be written (notices, progress) neither panics nor stops the
    // command: its results still reach stdout and its files the disk.
    let other = tmp_absent("full-stderr");
    let mut run = QUICK[2..].to_vec();
    let d = other.display().to_string();
    run.extend(["--paths", "200", "--out", &d]);
    let full = std::fs::OpenOptions::new().write(true).open("/dev/full").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_ensemble"))
        .args(&run)
        .stderr(Stdio::from(full))
        .output()
        .unwrap();
    assert!(o.status.success(), "{:?}", o.status);
    assert!(String::from_utf8_lossy(&o.stdout).contains("convergence, Φ(T) < ε"));
    assert!(other.join("summary.json").exists());
}

/// A reader that goes away (`ensemble … | head -1`) does not stop the command: it writes
/// its files and exits 0, with no panic on stderr (print! would have panicked on the
/// broken pipe, before summary.json was written).
#[test]
fn a_closed_stdout_does_not_stop_the_command_or_lose_its_files() {
    use std::process::{Command, Stdio};
    let dir = tmp_absent("closed-stdout");
    let d = dir.display().to_string();
    let sweep = tmp_absent("closed-stdout-sweep");
    let s = sweep.display().to_string();
    let mut run = QUICK[2..].to_vec();
    run.extend(["--paths", "2000", "--out", &d]);
    let sweep_args = [
        "sweep",
        "--c1",
        "0.1,0.2",
        "--paths",
        "500",
        "--dt",
        "0.05",
        "--t-end",
        "5",
        "--backend",
        "cpu",
        "--out",
        &s,
    ];
    for (args, file) in
        [(&run[..], dir.join("summary.json")), (&sweep_args[..], sweep.join("sweep_plot.csv"))]
    {
        let mut child = Command::new(env!("CARGO_BIN_EXE_ensemble"))
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // The read end closed before the command prints anything.
        drop(child.stdout.take());
        let o = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success() && !err.contains("panicked"), "{args:?}: {:?} {err}", o.status);
        assert!(file.exists(), "{args:?} did not write {}", file.display());
    }
}

/// Statistics that would not fit in memory (a billion checkpoints: some 18 TiB of Φ
/// histograms) are refused before anything runs or is written, as bad input naming
/// --checkpoints, instead of the process being killed for memory mid-run.
#[cfg(target_os = "linux")]
#[test]
fn checkpoints_whose_statistics_cannot_fit_in_memory_are_refused_before_anything_is_written() {
    let (run, sweep) = (tmp_absent("huge-checkpoints"), tmp_absent("huge-checkpoints-sweep"));
    let (r, s) = (run.display().to_string(), sweep.display().to_string());
    let huge = [
        "--paths",
        "10",
        "--t-end",
        "1e6",
        "--dt",
        "0.001",
        "--checkpoints",
        "1e9",
        "--backend",
        "cpu",
    ];
    for args in [
        &[&huge[..], &["--out", &r]].concat()[..],
        &[&["sweep", "--c1", "0.1,0.2", "--out", &s], &huge[..]].concat()[..],
    ] {
        let err = bad_input(args, "invalid --checkpoints: 1000000000 checkpoints may need");
        assert!(
            err.contains("TiB of memory for their statistics, but")
                && err.contains("each takes up to 42 KiB of memory"),
            "{err}"
        );
    }
    // Not even the directories they made are left.
    assert!(!run.exists(), "the run left its directory");
    assert!(!sweep.exists(), "the sweep left its directory (or sweep.json in it)");
    // verify keeps every path's checkpoints from both backends: refused before it runs
    // (its statistics alone, 10^5 checkpoints of 19 KiB, would fit).
    let o = ensemble(&[
        "verify",
        "--paths",
        "1e8",
        "--t-end",
        "500",
        "--checkpoints",
        "1e5",
        "--backend",
        "cpu",
    ]);
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{out}{err}");
    assert!(
        err.contains(
            "invalid --paths: verify keeps every path's Φ at each of its 100001 checkpoints from both backends: 100000000 paths need about"
        ),
        "{err}"
    );
    assert!(err.contains("TiB of memory, but") && out.is_empty(), "{out}{err}");
}

/// A run (or a shard, or a merge of shards) is never written into a sweep's directory nor
/// a sweep (or a sweep merge) into a run's: refused before anything is written, the
/// directory as it was. (Mixed, `plot` drew the run alone and neither kind's clean-up
/// removed the other's files.)
#[test]
fn a_run_and_a_sweep_never_share_a_directory() {
    let root = tmpdir("mixed-dirs");
    let at = |name: &str| root.join(name).display().to_string();
    const SMALL: [&str; 7] = ["--paths", "32", "--t-end", "5", "--backend", "cpu", "--quiet"];
    fn sweep<'a>(out: &'a str, more: &[&'a str]) -> Vec<&'a str> {
        [&["sweep", "--c2", "0.01,0.02", "--out", out][..], &SMALL[..], more].concat()
    }
    fn run<'a>(out: &'a str, more: &[&'a str]) -> Vec<&'a str> {
        [&["run", "--out", out][..], &SMALL[..], more].concat()
    }
    let (s, r, k) = (at("sweep"), at("run"), at("shard"));
    ensemble_ok(&sweep(&s, &[]));
    ensemble_ok(&run(&r, &[]));
    ensemble_ok(&run(&k, &["--shard", "0/2"]));
    let (run_shards, sweep_shards) = ([at("r0"), at("r1")], [at("s0"), at("s1")]);
    for (i, (a, b)) in run_shards.iter().zip(&sweep_shards).enumerate() {
        let spec = format!("{i}/2");
        ensemble_ok(&run(a, &["--shard", &spec]));
        ensemble_ok(&sweep(b, &["--shard", &spec]));
    }
    let before: Vec<_> = [&s, &r, &k].iter().map(|d| dir_contents(Path::new(d))).collect();
    bad_input(&run(&s, &[]), &format!("invalid --out: {s} holds a sweep (sweep.json)"));
    bad_input(&run(&s, &["--shard", "1/2"]), "holds a sweep (sweep.json)");
    bad_input(&sweep(&r, &[]), &format!("invalid sweep --out: {r} holds a run (summary.json)"));
    bad_input(&sweep(&k, &["--resume"]), "holds a shard of a run (shard.json)");
    bad_input(&["merge", &s, &run_shards[0], &run_shards[1]], "invalid merge OUT: ");
    bad_input(&["merge", &r, &sweep_shards[0], &sweep_shards[1]], "holds a run (summary.json)");
    let after: Vec<_> = [&s, &r, &k].iter().map(|d| dir_contents(Path::new(d))).collect();
    assert!(before == after, "a refused command changed a directory");
}

/// `scenario` with `engine` run as shards 0/2 and 1/2 under `base` and merged: the merge's
/// directory.
fn merged_halves(base: &Path, scenario: &[&str], engine: &[&str]) -> std::path::PathBuf {
    let shards: Vec<String> = (0..2)
        .map(|k| {
            let dir = base.join(format!("s{k}")).display().to_string();
            let spec = format!("{k}/2");
            let mut args = scenario.to_vec();
            args.extend(engine);
            args.extend(["--quiet", "--shard", &spec, "--out", &dir]);
            ensemble_ok(&args);
            dir
        })
        .collect();
    let merged = base.join("merged");
    ensemble_ok(&["merge", merged.to_str().unwrap(), &shards[0], &shards[1], "--quiet"]);
    merged
}

/// Paths that blew up to Φ ~ 1e34 without overflowing f32 (a complete graph of 40 agents at
/// too long a step): the mean of final Φ and of Φ at every checkpoint lies within the
/// values it averages. It came out as −2.3e-10 when Φ passed 4e28 (the fixed-point sum
/// wrapped), and two shards merge into the same numbers as one run.
#[test]
fn the_mean_of_blown_up_paths_lies_within_their_values() {
    let base = tmpdir("blown-up");
    let scenario = [
        "--agents",
        "40",
        "--graph",
        "complete",
        "--targets",
        "random",
        "--init",
        "gaussian",
        "--paths",
        "8",
        "--t-end",
        "4",
        "--dt",
        "0.2",
    ];
    for backend in ["cpu", "reference"] {
        let out = base.join(backend);
        let mut args = scenario.to_vec();
        args.extend(["--backend", backend, "--quiet", "--out", out.to_str().unwrap()]);
        ensemble_ok(&args);
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap())
                .unwrap();
        let f = &json["final_phi"];
        let (min, mean, max) =
            (f["min"].as_f64().unwrap(), f["mean"].as_f64().unwrap(), f["max"].as_f64().unwrap());
        assert!(
            min > 1e30 && min <= mean && mean <= max,
            "{backend}: final Φ {min:e} / {mean:e} / {max:e}"
        );
        let csv = std::fs::read_to_string(out.join("timeseries.csv")).unwrap();
        let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
        let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
        for line in csv.lines().skip(1) {
            let v: Vec<f64> = line.split(',').map(|x| x.parse().unwrap()).collect();
            assert!(v[col("mean")] >= v[col("q05")] * (1.0 - 1e-6), "{backend}: {line}");
        }
        assert!(
            csv.lines()
                .last()
                .unwrap()
                .split(',')
                .nth(col("mean"))
                .unwrap()
                .parse::<f64>()
                .unwrap()
                > 1e30
        );
    }
    let merged = merged_halves(&base, &scenario, &["--backend", "cpu"]);
    for file in ["stats.json", "timeseries.csv"] {
        assert_eq!(
            std::fs::read(merged.join(file)).unwrap(),
            std::fs::read(base.join("cpu").join(file)).unwrap(),
            "{file}"
        );
    }
}

/// Paths that reach their targets to rounding (one dimension, a path graph, no noise, the
/// centroid at the targets'): Φ(T) near 1e-27 in `f64` and near 3e-10 in `f32`. The mean
/// lies within the values it averages on every backend (the GPU's where there is an
/// adapter); in 2^-32 units, where each term
/// was rounded, it came out as 0 in `f64` and as 2.3e-10 (one unit) below every `f32` path's
/// Φ. Two shards merge into the same mean as one run.
#[test]
fn the_mean_of_paths_that_end_far_below_2_pow_minus_32_lies_within_their_values() {
    let base = tmpdir("tiny-phi");
    let scenario = [
        "--graph",
        "path",
        "--dim",
        "1",
        "--targets",
        "random",
        "--c1",
        "0",
        "--init",
        "gaussian:0.1",
        "--recentre",
        "--paths",
        "8",
        "--t-end",
        "200",
    ];
    let final_phi = |dir: &Path| {
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap())
                .unwrap();
        let f = &json["final_phi"];
        (f["min"].as_f64().unwrap(), f["mean"].as_f64().unwrap(), f["max"].as_f64().unwrap())
    };
    #[allow(unused_mut)]
    let mut engines = vec![
        ("f64", ["--precision", "f64"], 1e-20),
        ("reference", ["--backend", "reference"], 1e-20),
        ("f32", ["--backend", "cpu"], 1e-8),
    ];
    #[cfg(feature = "gpu")]
    if test_context().is_some() {
        engines.push(("gpu", ["--backend", "gpu"], 1e-8));
    }
    for (name, engine, below) in engines {
        let out = base.join(name);
        let mut args = scenario.to_vec();
        args.extend(engine);
        args.extend(["--quiet", "--out", out.to_str().unwrap()]);
        ensemble_ok(&args);
        let (min, mean, max) = final_phi(&out);
        assert!(
            min > 0.0 && max < below && min <= mean && mean <= max,
            "{name}: final Φ {min:e} / {mean:e} / {max:e}"
        );
    }
    let merged = merged_halves(&base, &scenario, &["--precision", "f64"]);
    assert_eq!(
        std::fs::read(merged.join("stats.json")).unwrap(),
        std::fs::read(base.join("f64").join("stats.json")).unwrap()
    );
    assert_eq!(final_phi(&merged), final_phi(&base.join("f64")));
}

/// A formation 3000 wide has Φ of 1e8 to 1e9: its quantiles spread over its values, on
/// the CPU and (binned there below 1e8, on the host from there up) the GPU. Every Φ above
/// 1e8 used to share the histogram's overflow bin, where each quantile came out as the
/// smallest Φ.
#[test]
fn a_large_formations_quantiles_spread_over_its_values() {
    let base = tmpdir("large-formation");
    #[allow(unused_mut)]
    let mut backends = vec!["cpu", "reference"];
    #[cfg(feature = "gpu")]
    if test_context().is_some() {
        backends.push("gpu");
    }
    for backend in backends {
        let out = base.join(backend);
        ensemble_ok(&[
            "--agents",
            "20",
            "--graph",
            "circle",
            "--targets",
            "random:3000",
            "--init",
            "gaussian:6000",
            "--paths",
            "3000",
            "--t-end",
            "0.5",
            "--dt",
            "0.01",
            "--checkpoints",
            "2",
            "--backend",
            backend,
            "--quiet",
            "--out",
            out.to_str().unwrap(),
        ]);
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap())
                .unwrap();
        let f = &json["final_phi"];
        let q: Vec<f64> = ["min", "q05", "q25", "q50", "q75", "q95", "max"]
            .iter()
            .map(|k| f[k].as_f64().unwrap())
            .collect();
        assert!(q[0] > 1e8, "{backend}: {q:?}");
        assert!(q.windows(2).all(|w| w[0] < w[1]), "{backend}: final Φ quantiles {q:?}");
        let csv = std::fs::read_to_string(out.join("timeseries.csv")).unwrap();
        let last: Vec<f64> =
            csv.lines().last().unwrap().split(',').map(|x| x.parse().unwrap()).collect();
        // t, paths, q05, q25, q50, q75, q95, …
        assert!(last[2..7].windows(2).all(|w| w[0] < w[1]), "{backend}: {last:?}");
    }
}

/// A run, a shard or a merge without `--resume` into a directory that holds a run of
/// another scenario is refused before anything runs, naming what differs, and leaves the
/// directory as it was (one mistyped `--seed` replaced a night's run without a word);
/// `--overwrite` replaces it. A run of the same scenario with other paths is replaced as
/// before, after the note of what `--resume` would keep.
#[test]
fn a_run_of_another_scenario_is_replaced_only_with_overwrite() {
    fn args(v: &[String]) -> Vec<&str> {
        v.iter().map(String::as_str).collect()
    }
    let (dir, shards) = (tmpdir("overwrite"), tmpdir("overwrite-shards"));
    let d = dir.display().to_string();
    let quick = [
        "--paths",
        "40",
        "--t-end",
        "5",
        "--dt",
        "0.05",
        "--backend",
        "cpu",
        "--quiet",
        "--save-paths",
    ];
    let into = |extra: &[&str], out: &str| -> Vec<String> {
        [&quick[..], extra, &["--out", out]].concat().iter().map(|s| s.to_string()).collect()
    };
    ensemble_ok(&args(&into(&["--seed", "1"], &d)));
    let before = dir_contents(&dir);
    let refused = "holds a complete run of 40 paths of another scenario (graph_seed: 1 there, 2 here; seed: 1 there, 2 here)";
    let err = bad_input(&args(&into(&["--seed", "2"], &d)), refused);
    assert!(err.contains("--overwrite"), "{err}");
    bad_input(&args(&into(&["--seed", "2", "--shard", "0/2"], &d)), refused);
    // The merge of another scenario's shards too.
    let parts: Vec<String> =
        (0..2).map(|k| shards.join(format!("s{k}")).display().to_string()).collect();
    for (k, p) in parts.iter().enumerate() {
        ensemble_ok(&args(&into(&["--seed", "2", "--shard", &format!("{k}/2")], p)));
    }
    let merge = ["merge", "--quiet", &d, &parts[0], &parts[1]];
    bad_input(&merge, "holds a complete run of 40 paths of another scenario (graph_seed: 1 there, 2 here; seed: 1 there, 2 here)");
    assert_eq!(dir_contents(&dir), before, "a refused command touched the directory");
    // --overwrite replaces it; so does the merge with it.
    ensemble_ok(&args(&into(&["--seed", "3", "--overwrite"], &d)));
    let summary = std::fs::read_to_string(dir.join("summary.json")).unwrap();
    assert!(summary.contains("\"seed\": 3"), "{summary}");
    ensemble_ok(&[&merge[..], &["--overwrite"]].concat());
    assert!(std::fs::read_to_string(dir.join("summary.json")).unwrap().contains("\"seed\": 2"));
    // The same scenario with more paths needs no --overwrite.
    let mut more = into(&["--seed", "2"], &d);
    more[1] = "60".into();
    ensemble_ok(&args(&more));
    assert!(std::fs::read_to_string(dir.join("summary.json"))
        .unwrap()
        .contains("\"paths_completed\": 60"));
}

/// A directory (or anything but a plain file) at a name a run or sweep writes is refused
/// before any path runs, with nothing written: the run used to do all its work and fail
/// in the middle of its commit, leaving `.commit.json`, temporaries and a mix of files.
#[test]
fn a_non_file_at_an_output_name_is_refused_before_anything_runs() {
    let quick = [
        "--paths",
        "8",
        "--t-end",
        "1",
        "--dt",
        "0.05",
        "--backend",
        "cpu",
        "--quiet",
        "--save-paths",
    ];
    for name in [
        "summary.json",
        "paths.csv",
        "stats.json",
        "timeseries.csv",
        "manifest.json",
        "phi_band.png",
    ] {
        let dir = tmpdir("non-file-name");
        std::fs::create_dir(dir.join(name)).unwrap();
        let before = dir_contents(&dir);
        let d = dir.display().to_string();
        let err = bad_input(
            &[&quick[..], &["--out", &d, "--plot"]].concat(),
            &format!("{name} is not a plain file"),
        );
        assert!(err.contains("invalid --out"), "{err}");
        assert_eq!(dir_contents(&dir), before, "{name}: something was written");
        assert_eq!(
            std::fs::read_dir(&*dir).unwrap().count(),
            1,
            "{name}: only the directory in the way"
        );
    }
    let dir = tmpdir("non-file-sweep");
    std::fs::create_dir(dir.join("sweep.csv")).unwrap();
    let d = dir.display().to_string();
    bad_input(
        &[
            "sweep",
            "--paths",
            "4",
            "--t-end",
            "1",
            "--dt",
            "0.05",
            "--c2",
            "0.01,0.02",
            "--quiet",
            "--out",
            &d,
        ],
        "sweep.csv is not a plain file",
    );
    assert_eq!(std::fs::read_dir(&*dir).unwrap().count(), 1, "the sweep wrote something");
}

/// Messages that named what the user did not do now say what they did and what is
/// allowed: a merge whose output was left out (its first shard is taken as OUT), a
/// `--horizon-c2` that is no positive number (reported as an invalid `--t-end`), and a
/// graph file saved with a byte order mark (its first index was "not a non-negative
/// integer", the mark invisible), which now reads as the file's content.
#[test]
fn unclear_messages_say_what_the_user_did_and_what_is_allowed() {
    let dir = tmpdir("unclear");
    let quick = ["--paths", "9", "--t-end", "1", "--dt", "0.05", "--backend", "cpu", "--quiet"];
    let shards: Vec<String> =
        (0..3).map(|k| dir.join(format!("s{k}")).display().to_string()).collect();
    for (k, s) in shards.iter().enumerate() {
        ensemble_ok(&[&quick[..], &["--shard", &format!("{k}/3"), "--out", s]].concat());
    }
    let err = bad_input(
        &["merge", &shards[0], &shards[1], &shards[2]],
        "it is taken as OUT, the directory given first",
    );
    assert!(!err.contains("missing"), "{err}");
    let o = dir.join("sweep").display().to_string();
    for k in ["0", "-5", "nan"] {
        let err = bad_input(
            &["sweep", "--c2", "0.01,0.02", "--horizon-c2", k, "--paths", "4", "--out", &o],
            "invalid --horizon-c2",
        );
        assert!(!err.contains("--t-end"), "{k}: {err}");
    }
    let graph = dir.join("bom.txt");
    std::fs::write(&graph, "\u{feff}0 1\n1 2\n2 3\n3 4\n").unwrap();
    let with_bom = format!("file:{}", graph.display());
    std::fs::write(dir.join("plain.txt"), "0 1\n1 2\n2 3\n3 4\n").unwrap();
    let plain = format!("file:{}", dir.join("plain.txt").display());
    let (a, _) = ensemble_ok(&[&quick[..], &["--graph", &with_bom]].concat());
    let (b, _) = ensemble_ok(&[&quick[..], &["--graph", &plain]].concat());
    let body = |s: &str| {
        s.lines()
            .filter(|l| !l.contains("wall") && !l.contains("graph file:"))
            .collect::<Vec<_>>()
            .join("\n")
    };
    assert_eq!(body(&a), body(&b), "a byte order mark changed the graph");
}

/// The tool replaces or removes only files it can show it wrote: a `manifest.json` it did
/// not write made a run (and `merge`) delete the files it listed; now that directory is
/// refused with nothing touched. A file its manifest lists that was edited since, or a
/// file at a run's name that no manifest lists, is refused the same way (`--resume` and
/// `plot` included), while a manifest of an earlier build, which lists only a run's
/// files, is taken as it was.
#[test]
fn a_directory_is_refused_where_files_are_not_provably_the_runs() {
    let base = tmpdir("ownership");
    let quick = ["--paths", "20", "--t-end", "2", "--dt", "0.05", "--backend", "cpu", "--quiet"];
    let foreign = base.join("foreign");
    std::fs::create_dir(&foreign).unwrap();
    std::fs::write(foreign.join("data.csv"), "precious\n").unwrap();
    std::fs::write(foreign.join("manifest.json"), r#"{"name":"x","files":["data.csv"]}"#).unwrap();
    let before = dir_contents(&foreign);
    let f = foreign.display().to_string();
    bad_input(
        &[&quick[..], &["--out", &f]].concat(),
        "was not written by this program: it lists data.csv",
    );
    let shards: Vec<String> =
        (0..2).map(|k| base.join(format!("s{k}")).display().to_string()).collect();
    for (k, s) in shards.iter().enumerate() {
        ensemble_ok(&[&quick[..], &["--shard", &format!("{k}/2"), "--out", s]].concat());
    }
    bad_input(&["merge", "--quiet", &f, &shards[0], &shards[1]], "was not written by this program");
    assert_eq!(dir_contents(&foreign), before, "a refused command touched the user's files");

    // A file the run wrote, edited since: a rerun, --resume and plot refuse it by name.
    let run = base.join("run");
    let r = run.display().to_string();
    let args = [&quick[..], &["--save-paths", "--out", &r]].concat();
    ensemble_ok(&args);
    let ts = run.join("timeseries.csv");
    let mut edited = std::fs::read_to_string(&ts).unwrap();
    edited.push_str("# mine\n");
    std::fs::write(&ts, &edited).unwrap();
    let before = dir_contents(&run);
    let changed = "timeseries.csv is not as the run that wrote it left it";
    bad_input(&args, changed);
    bad_input(&[&args[..], &["--resume"]].concat(), changed);
    bad_input(&["plot", &r, "--quiet"], changed);
    assert_eq!(dir_contents(&run), before);

    // A file at a run's name that no manifest lists is the user's.
    let fresh = base.join("fresh");
    std::fs::create_dir(&fresh).unwrap();
    std::fs::write(fresh.join("paths.csv"), "mine\n").unwrap();
    bad_input(
        &[&quick[..], &["--out", &fresh.display().to_string()]].concat(),
        "paths.csv is not a file of a run there",
    );
    assert_eq!(std::fs::read_to_string(fresh.join("paths.csv")).unwrap(), "mine\n");

    // An earlier build's manifest (no marker, a run's files only) is taken as it was.
    std::fs::write(&ts, edited.trim_end_matches("# mine\n")).unwrap();
    let listed = ["paths.csv", "formation.json", "timeseries.csv", "stats.json", "summary.json"];
    std::fs::write(run.join("manifest.json"), serde_json::json!({ "files": listed }).to_string())
        .unwrap();
    ensemble_ok(&[&quick[..], &["--out", &r]].concat());
    assert!(
        !run.join("paths.csv").exists(),
        "the earlier run's paths.csv stayed beside the new run"
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["schema"], "formation-ensemble/manifest/v1");
    assert_eq!(m["sha256"].as_object().unwrap().len(), m["files"].as_array().unwrap().len(), "{m}");
}

/// A request refused or failed after its directory was made leaves no directory it made
/// (a fresh run that failed left its empty --out, parents included), and a sweep whose
/// paths files would not fit is refused before it writes sweep.json.
#[test]
fn a_refused_request_leaves_no_directory_it_created_and_writes_nothing() {
    let base = tmpdir("refused-leaves-nothing");
    let out = base.join("new").join("deep");
    let o = out.display().to_string();
    // paths.csv for 4e9 paths needs some 200 GB.
    let huge = [
        "--paths",
        "4e9",
        "--t-end",
        "1",
        "--dt",
        "0.05",
        "--backend",
        "cpu",
        "--quiet",
        "--save-paths",
    ];
    bad_input(&[&huge[..], &["--out", &o]].concat(), "needs about");
    assert!(!base.join("new").exists(), "the refused run left the directories it made");
    let sweep = base.join("sweep");
    let s = sweep.display().to_string();
    let args = [
        "sweep",
        "--c2",
        "0.01,0.02",
        "--paths",
        "4e9",
        "--t-end",
        "1",
        "--dt",
        "0.05",
        "--save-paths",
        "--quiet",
        "--out",
        &s,
    ];
    bad_input(&args, "needs about");
    assert!(!sweep.exists(), "the refused sweep left its directory (or sweep.json in it)");
    // A directory that was there stays, and so does what it held.
    std::fs::create_dir(&sweep).unwrap();
    std::fs::write(sweep.join("notes.txt"), "mine").unwrap();
    bad_input(&args, "needs about");
    assert_eq!(
        std::fs::read_dir(&sweep).unwrap().count(),
        1,
        "the refused sweep wrote into the directory"
    );
}
