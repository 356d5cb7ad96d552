//! Sharded ensembles: the merge of all shards writes exactly what one run of every path
//! writes, and a wrong set of shards is refused by name.

mod common;
#[allow(unused_imports)]
use common::*;

use std::path::Path;
use std::process::Command;

const SCENARIO: [&str; 12] = [
    "--paths",
    "203",
    "--graph",
    "circle",
    "--init",
    "gaussian:0.8",
    "--dt",
    "0.05",
    "--t-end",
    "150",
    "--backend",
    "cpu",
];

/// summary.json without what legitimately differs between runs: timings and thread counts.
fn numbers(dir: &Path) -> serde_json::Value {
    let mut j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    j["run"]["wall_s"] = 0.into();
    j["run"]["path_steps_per_s"] = 0.into();
    j["backend"]["description"] = "".into();
    j
}

fn run_shards(base: &Path, m: u32) -> Vec<String> {
    (0..m)
        .map(|k| {
            let d = base.join(format!("shard-{k}"));
            let mut args = SCENARIO.to_vec();
            let (spec, out) = (format!("{k}/{m}"), d.display().to_string());
            args.extend(["--quiet", "--shard", &spec, "--out", &out]);
            let o = ensemble(&args);
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            out
        })
        .collect()
}

#[test]
fn merged_shards_equal_one_run_exactly() {
    let whole = tmp_absent("whole");
    let mut args = SCENARIO.to_vec();
    let w = whole.display().to_string();
    args.extend(["--quiet", "--out", &w]);
    assert!(ensemble(&args).status.success());
    let base = tmp_absent("parts");
    let shards = run_shards(&base, 4);
    let merged = base.join("merged");
    let mut margs = vec!["merge", merged.to_str().unwrap()];
    // Any order.
    margs.extend(shards.iter().rev().map(String::as_str));
    let o = ensemble(&margs);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(numbers(&whole), numbers(&merged));
    for f in ["timeseries.csv", "stats.json", "formation.json"] {
        assert_eq!(
            std::fs::read(whole.join(f)).unwrap(),
            std::fs::read(merged.join(f)).unwrap(),
            "{f} differs"
        );
    }
    // OUT given with --out, as run takes it: the same merge.
    let flagged = base.join("merged-flag");
    let mut fargs = vec!["merge", "--quiet", "--out", flagged.to_str().unwrap()];
    fargs.extend(shards.iter().map(String::as_str));
    ensemble_ok(&fargs);
    assert_eq!(numbers(&merged), numbers(&flagged));
    assert_eq!(
        std::fs::read(merged.join("stats.json")).unwrap(),
        std::fs::read(flagged.join("stats.json")).unwrap()
    );
    let o = ensemble(&["merge", flagged.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no shard directory given"));
    // Rerunning a finished array task keeps the shard as it was.
    let before = std::fs::read(base.join("shard-2/shard.json")).unwrap();
    let mut args = SCENARIO.to_vec();
    let out = base.join("shard-2").display().to_string();
    args.extend(["--quiet", "--shard", "2/4", "--out", &out]);
    let o = ensemble(&args);
    assert!(o.status.success() && String::from_utf8_lossy(&o.stdout).contains("already done"));
    assert_eq!(before, std::fs::read(base.join("shard-2/shard.json")).unwrap());
}

#[test]
fn merge_draws_the_merged_ensembles_figures_with_plot() {
    let base = tmp_absent("merge-plot");
    let shards = run_shards(&base, 2);
    let merged = base.join("merged");
    let m = merged.to_str().unwrap();
    let with = |extra: &[&str]| {
        let mut args = vec!["merge", "--quiet"];
        args.extend(extra);
        args.push(m);
        args.extend(shards.iter().map(String::as_str));
        ensemble(&args)
    };
    // Options that would draw nothing, or belong to a sweep, are refused before OUT exists.
    for (extra, needle) in [
        (&["--format", "png"][..], "given without --plot"),
        (&["--plot-eps", "0.01"][..], "only when merging the shards of a sweep"),
        (&["--plot", "--height", "9000"][..], "100 ..= 8000 pixels"),
    ] {
        let o = with(extra);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{extra:?}: {err}");
        assert!(err.contains(needle), "{extra:?}: expected '{needle}' in {err}");
        assert!(!merged.exists(), "{extra:?} created OUT");
    }
    let o = with(&["--plot", "--format", "png", "--width", "500", "--height", "300"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for name in ["phi_band", "convergence", "hit_times", "final_phi", "formation"] {
        let png = std::fs::read(merged.join(format!("{name}.png"))).unwrap();
        // The PNG header's width and height (big-endian, bytes 16..24).
        assert_eq!(
            (&png[16..20], &png[20..24]),
            (&500u32.to_be_bytes()[..], &300u32.to_be_bytes()[..]),
            "{name}.png"
        );
        assert!(!merged.join(format!("{name}.svg")).exists());
    }
    let manifest = std::fs::read_to_string(merged.join("manifest.json")).unwrap();
    assert!(manifest.contains("formation.png") && manifest.contains("stats.json"), "{manifest}");
    // A merge again without --plot removes the figures the earlier one drew (the manifest).
    assert!(with(&[]).status.success());
    assert!(!merged.join("phi_band.png").exists());
}

#[test]
fn missing_repeated_or_foreign_shards_are_named() {
    let base = tmp_absent("bad");
    let shards = run_shards(&base, 3);
    let out = base.join("merged").display().to_string();
    let check = |extra: &[&str], needle: &str| {
        let mut args = vec!["merge", out.as_str()];
        args.extend(extra);
        let o = ensemble(&args);
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains(needle), "expected '{needle}' in: {err}");
    };
    check(&[&shards[0], &shards[2]], "1/3 missing");
    check(&[&shards[0], &shards[1], &shards[1], &shards[2]], "appears twice");
    // A shard of another scenario (another seed).
    let other = base.join("other").display().to_string();
    let mut args = SCENARIO.to_vec();
    args.extend(["--seed", "9", "--quiet", "--shard", "1/3", "--out", &other]);
    assert!(ensemble(&args).status.success());
    check(&[&shards[0], &other, &shards[2]], "belongs to scenario");
    // A shard drawn with another noise-stream layout is never merged with these.
    let old = base.join("old");
    std::fs::create_dir_all(&old).unwrap();
    let mut j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(base.join("shard-1/shard.json")).unwrap())
            .unwrap();
    assert_eq!(j["stream_version"], formation_ensemble::rng::STREAM_VERSION);
    j.as_object_mut().unwrap().remove("stream_version"); // as written before versions were recorded
    std::fs::write(old.join("shard.json"), j.to_string()).unwrap();
    check(&[&shards[0], old.to_str().unwrap(), &shards[2]], "noise-stream version 1");
    check(&["/no/such/shard"], "/no/such/shard");
    // A directory that is not a shard says what it is.
    let run = base.join("a-run").display().to_string();
    let mut args = SCENARIO.to_vec();
    args.extend(["--quiet", "--out", &run]);
    assert!(ensemble(&args).status.success());
    check(
        &[&shards[0], &run, &shards[2]],
        "a-run holds no shard.json: a run's directory (summary.json), not a shard",
    );
    let sweep = base.join("a-sweep").display().to_string();
    ensemble_ok(&[
        "sweep",
        "--c1",
        "0.1,0.2",
        "--paths",
        "4",
        "--dt",
        "0.05",
        "--t-end",
        "5",
        "--backend",
        "cpu",
        "--quiet",
        "--out",
        &sweep,
    ]);
    check(&[&shards[0], &sweep], "a-sweep holds no shard.json: a sweep's directory (sweep.json), among shards of an ensemble");
    check(&[base.to_str().unwrap()], "holds no shard.json: no shard");
    // A refused merge creates nothing.
    assert!(!base.join("merged").exists(), "a refused merge left its OUT behind");
    // OUT forgotten (`merge run/shard-*`): the first shard would be OUT and lose its
    // shard.json; refused, and so is OUT holding another shard.
    let first = std::fs::read(base.join("shard-0/shard.json")).unwrap();
    let o = ensemble(&["merge", &shards[0], &shards[0], &shards[1], &shards[2]]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("shard-0 is the shard") && err.contains("would replace its files"),
        "{err}"
    );
    assert_eq!(std::fs::read(base.join("shard-0/shard.json")).unwrap(), first);
    assert!(!base.join("shard-0/summary.json").exists());
    let o = ensemble(&["merge", &other, &shards[0], &shards[1], &shards[2]]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("holds a shard (shard.json), which the merge would delete"), "{err}");
    assert!(base.join("other/shard.json").exists() && !base.join("other/summary.json").exists());
}

/// `--save-paths` with `--shard`: each shard writes its paths' rows, and the merge joins
/// them into the `paths.csv` one run of all paths writes, byte for byte; a set of shards
/// of which only some wrote one, or a damaged one, is refused by name.
#[test]
fn shards_with_save_paths_merge_into_one_runs_paths_csv() {
    let whole = tmp_absent("paths-whole");
    let w = whole.display().to_string();
    ensemble_ok(&[&SCENARIO[..], &["--quiet", "--save-paths", "--out", &w]].concat());
    let base = tmp_absent("paths-parts");
    let shard = |k: u32, extra: &[&str]| {
        let out = base.join(format!("shard-{k}")).display().to_string();
        let spec = format!("{k}/3");
        let o = ensemble(&[&SCENARIO[..], &["--shard", &spec, "--out", &out], extra].concat());
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        (out, String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr))
    };
    let s0 = shard(0, &["--save-paths"]).0;
    let s2 = shard(2, &["--save-paths"]).0;
    // Shard 1 without: the merge refuses before OUT exists, or merges only the
    // statistics with --no-paths.
    let s1 = shard(1, &[]).0;
    let merged = base.join("merged");
    let m = merged.display().to_string();
    let o = ensemble(&["merge", &m, &s0, &s1, &s2]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("wrote paths.csv (--save-paths) but")
            && err.contains("shard-1 did not")
            && err.contains("--no-paths"),
        "{err}"
    );
    assert!(!merged.exists());
    let stats_only = base.join("stats-only");
    ensemble_ok(&["merge", "--quiet", "--no-paths", stats_only.to_str().unwrap(), &s0, &s1, &s2]);
    assert!(!stats_only.join("paths.csv").exists());
    assert_eq!(numbers(&stats_only)["files"]["paths"], serde_json::Value::Null);
    // Rerun with --save-paths, the finished shard runs again to add its rows; once more,
    // it is kept.
    let (_, out) = shard(1, &["--save-paths"]);
    assert!(out.contains("shard 1/3: paths 67..135 done"), "{out}");
    assert!(out.contains(&format!("shard 1/3 is done but has no paths.csv in {s1}; running its 68 paths again to write it")), "{out}");
    let (_, out) = shard(1, &["--save-paths"]);
    assert!(out.contains("already done"), "{out}");
    ensemble_ok(&["merge", "--quiet", &m, &s2, &s0, &s1]);
    assert_eq!(
        std::fs::read(whole.join("paths.csv")).unwrap(),
        std::fs::read(merged.join("paths.csv")).unwrap()
    );
    assert_eq!(numbers(&merged), numbers(&whole));
    let manifest = std::fs::read_to_string(merged.join("manifest.json")).unwrap();
    assert!(manifest.contains("\"paths.csv\""), "{manifest}");
    // A shard's paths.csv with a row lost is refused by file and line.
    let part = base.join("shard-1/paths.csv");
    let text = std::fs::read_to_string(&part).unwrap();
    let mut lines: Vec<&str> = text.lines().collect();
    lines.remove(5);
    std::fs::write(&part, lines.join("\n") + "\n").unwrap();
    let again = base.join("again");
    let o = ensemble(&["merge", again.to_str().unwrap(), &s0, &s1, &s2]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("shard-1/paths.csv")
            && err.contains("line 6")
            && err.contains("is not path 71"),
        "{err}"
    );
    assert!(!again.join("summary.json").exists() && !again.join("paths.csv").exists());
    // shard.json's paths_file names a file beside it, never one elsewhere.
    let json = base.join("shard-1/shard.json");
    let mut j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(j["paths_file"], "paths.csv");
    j["paths_file"] = "../shard-0/paths.csv".into();
    std::fs::write(&json, j.to_string()).unwrap();
    let o = ensemble(&["merge", again.to_str().unwrap(), &s0, &s1, &s2]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("names paths_file '../shard-0/paths.csv'"), "{err}");
}

/// The merged formation picture takes the first paths' final states from whichever
/// shards hold them: here shards of 3 paths, so shards 0 and 1.
#[test]
fn the_formation_picture_of_a_merge_spans_shards() {
    let base = tmp_absent("formation");
    let mut sc = SCENARIO.to_vec();
    sc[1] = "9";
    let run = |extra: &[&str]| {
        let mut args = sc.clone();
        args.extend(["--quiet"]);
        args.extend(extra);
        ensemble_ok(&args);
    };
    let whole = base.join("whole").display().to_string();
    run(&["--out", &whole]);
    let shards: Vec<String> =
        (0..3).map(|k| base.join(format!("shard-{k}")).display().to_string()).collect();
    for (k, d) in shards.iter().enumerate() {
        run(&["--shard", &format!("{k}/3"), "--out", d]);
    }
    let merged = base.join("merged");
    let mut margs = vec!["merge", "--quiet", merged.to_str().unwrap()];
    margs.extend(shards.iter().map(String::as_str));
    ensemble_ok(&margs);
    let read = |d: &Path| std::fs::read(d.join("formation.json")).unwrap();
    assert_eq!(read(Path::new(&whole)), read(&merged));
    // So `plot` draws every figure of the merge, the formation too.
    ensemble_ok(&["plot", "--quiet", merged.to_str().unwrap()]);
    assert!(merged.join("formation.png").exists() && merged.join("phi_band.png").exists());
}

/// Shards run on backends of different arithmetic merge, but the summary says so: its
/// backend is `mixed`, named shard by shard, with a note on stderr.
#[test]
fn shards_of_different_backends_are_recorded_as_mixed() {
    let base = tmp_absent("mixed");
    let mut shards = run_shards(&base, 2);
    let f64_shard = base.join("shard-1-f64").display().to_string();
    let mut args = SCENARIO.to_vec();
    args.extend(["--precision", "f64", "--quiet", "--shard", "1/2", "--out", &f64_shard]);
    assert!(ensemble(&args).status.success());
    shards[1] = f64_shard;
    let out = base.join("merged");
    let (_, err) = ensemble_ok(&["merge", out.to_str().unwrap(), &shards[0], &shards[1]]);
    assert!(err.contains("different arithmetic"), "{err}");
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let b = &j["backend"];
    assert_eq!((b["kind"].as_str(), b["precision"].as_str()), (Some("cpu"), Some("mixed")), "{b}");
    let d = b["description"].as_str().unwrap();
    assert!(
        d.contains("f32")
            && d.contains("for shard 0;")
            && d.contains("f64")
            && d.ends_with("for shard 1"),
        "{d}"
    );
}

#[test]
fn slurm_scripts_run_an_array_and_a_dependent_merge() {
    let dir = tmp_absent("slurm");
    let d = dir.display().to_string();
    let o = ensemble(&[
        "slurm",
        "--paths",
        "1000",
        "--graph",
        "star",
        "--shards",
        "4",
        "--partition",
        "gpu",
        "--gpus-per-task",
        "1",
        "--time",
        "01:30:00",
        "--backend",
        "gpu",
        "--out",
        &d,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let array = std::fs::read_to_string(dir.join("shards.sbatch")).unwrap();
    for needle in [
        "#SBATCH --array=0-3",
        "SLURM_ARRAY_TASK_ID",
        "--shard \"$K/4\"",
        "#SBATCH --partition=\"gpu\"",
        "#SBATCH --gpus-per-task=1",
        "#SBATCH --time=01:30:00",
        "--backend gpu",
    ] {
        assert!(array.contains(needle), "shards.sbatch lacks {needle}:\n{array}");
    }
    let merge = std::fs::read_to_string(dir.join("merge.sbatch")).unwrap();
    assert!(merge.contains(" merge ") && merge.contains("shard-3"), "{merge}");
    // Both run where the scripts were written, wherever they are submitted from.
    let chdir = format!("#SBATCH --chdir=\"{}\"\n", std::env::current_dir().unwrap().display());
    assert!(array.contains(&chdir) && merge.contains(&chdir), "{chdir}:\n{array}\n{merge}");
    assert!(String::from_utf8_lossy(&o.stdout).contains("--dependency=afterok"));
    // The scenario the tasks read is the resolved one.
    let scen = std::fs::read_to_string(dir.join("scenario.toml")).unwrap();
    assert!(scen.contains("paths = 1000") && scen.contains("graph = \"star\""));
    let o = ensemble(&["slurm", "--shards", "2", "--time", "90min", "--out", &d]);
    assert_eq!(o.status.code(), Some(2));
    // sbatch's days form is written as given; a minute of 60 is refused before anything
    // is written.
    let days = tmp_absent("slurm-days");
    let o = ensemble(&[
        "slurm",
        "--shards",
        "2",
        "--time",
        "2-12:30",
        "--out",
        &days.display().to_string(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(std::fs::read_to_string(days.join("shards.sbatch"))
        .unwrap()
        .contains("#SBATCH --time=2-12:30\n"));
    let typo = tmp_absent("slurm-typo");
    let o = ensemble(&[
        "slurm",
        "--shards",
        "2",
        "--time",
        "1:60:00",
        "--out",
        &typo.display().to_string(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("invalid --time: '1:60:00' has 60 minutes"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!typo.exists(), "nothing written");
    // What sbatch would refuse only at submission, and tasks without paths, are refused
    // before anything is written.
    for (extra, needle) in [
        (
            &["--shards", "2", "--gpus-per-task", "0"][..],
            "invalid --gpus-per-task: 0 (allowed: an integer ≥ 1",
        ),
        (&["--shards", "2", "--partition", " "][..], "invalid --partition: an empty name"),
        (
            &["--paths", "3", "--shards", "4"][..],
            "invalid --shards: 4 for 3 paths (allowed: at most one shard per path)",
        ),
    ] {
        let mut args = vec!["slurm", "--out", typo.to_str().unwrap()];
        args.extend(extra);
        let o = ensemble(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
        assert!(!typo.exists(), "{args:?} wrote scripts");
    }
}

/// Runs the scripts `ensemble slurm` wrote as Slurm would (each array task with its
/// SLURM_ARRAY_TASK_ID, then the merge), without Slurm.
fn run_scripts(dir: &Path, tasks: u32) {
    for k in 0..tasks {
        let o = Command::new("bash")
            .arg(dir.join("shards.sbatch"))
            .env("SLURM_ARRAY_TASK_ID", k.to_string())
            .output()
            .unwrap();
        assert!(o.status.success(), "task {k}: {}", String::from_utf8_lossy(&o.stderr));
    }
    let o = Command::new("bash").arg(dir.join("merge.sbatch")).output().unwrap();
    assert!(o.status.success(), "merge: {}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn slurm_scripts_of_an_ensemble_merge_into_one_run() {
    let dir = tmp_absent("slurm-run");
    let d = dir.display().to_string();
    let mut args = vec!["slurm", "--shards", "3", "--out", &d];
    args.extend(&SCENARIO[..SCENARIO.len() - 2]);
    // Figure options without --plot would draw nothing: refused before anything is written.
    let o = ensemble(&[&args[..], &["--format", "svg"]].concat());
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("given without --plot"));
    assert!(!dir.exists());
    // The engine options reach the tasks: f64 (so the numbers below are the f64 run's)
    // and the batch.
    args.extend([
        "--plot",
        "--format",
        "svg",
        "--save-paths",
        "--precision",
        "f64",
        "--batch",
        "50",
        "--threads",
        "2",
        "--save-every",
        "30",
    ]);
    let o = ensemble(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let merge = std::fs::read_to_string(dir.join("merge.sbatch")).unwrap();
    assert!(merge.contains(" merge --plot --format=svg --width=900 --height=560 "), "{merge}");
    let scripts = std::fs::read_to_string(dir.join("shards.sbatch")).unwrap();
    assert!(
        scripts.contains(
            "--backend auto --precision f64 --batch 50 --threads 2 --save-paths --save-every 30"
        ),
        "{scripts}"
    );
    // The tasks on this machine: the CPU (`auto` would take a software adapter).
    std::fs::write(dir.join("shards.sbatch"), scripts.replace("--backend auto", "--backend cpu"))
        .unwrap();
    run_scripts(&dir, 3);
    // A rerun of every task and of the merge changes nothing.
    let before = std::fs::read(dir.join("merged/stats.json")).unwrap();
    run_scripts(&dir, 3);
    assert_eq!(before, std::fs::read(dir.join("merged/stats.json")).unwrap());
    let whole = tmp_absent("slurm-run-whole");
    let mut args = SCENARIO.to_vec();
    let w = whole.display().to_string();
    args.extend(["--quiet", "--save-paths", "--precision", "f64", "--out", &w]);
    assert!(ensemble(&args).status.success());
    assert_eq!(numbers(&whole), numbers(&dir.join("merged")));
    let summary = std::fs::read_to_string(dir.join("merged/summary.json")).unwrap();
    assert!(summary.contains("\"precision\": \"f64\""), "{summary}");
    // The tasks wrote their paths' rows (--save-paths) and the merge joined them.
    assert_eq!(
        std::fs::read(whole.join("paths.csv")).unwrap(),
        std::fs::read(dir.join("merged/paths.csv")).unwrap()
    );
    // The merge job drew the merged ensemble's figures, as SVG only.
    assert!(dir.join("merged/phi_band.svg").exists() && !dir.join("merged/phi_band.png").exists());
    // The same job again into the same directory is fine (its shards are kept); another
    // scenario or another split is refused before the scripts change.
    let base = ["slurm", "--out", &d];
    ensemble_ok(&[&base[..], &["--shards", "3"], &SCENARIO[..SCENARIO.len() - 2]].concat());
    let scripts = std::fs::read(dir.join("shards.sbatch")).unwrap();
    for (extra, needle) in [
        (vec!["--shards", "3", "--seed", "9"], "shard-0 holds shard 0/3 of scenario "),
        (
            vec!["--shards", "3", "--seed", "9"],
            "(graph_seed: 1 there, 9 here; seed: 1 there, 9 here), not one of this scenario",
        ),
        (vec!["--shards", "4"], "not one of this scenario"),
    ] {
        let o = ensemble(&[&base[..], &extra[..], &SCENARIO[..SCENARIO.len() - 2]].concat());
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(
            err.contains(needle) && err.contains("a new --out"),
            "expected '{needle}' in: {err}"
        );
    }
    assert_eq!(std::fs::read(dir.join("shards.sbatch")).unwrap(), scripts);
}

/// sweep.csv without its wall-time column.
fn sweep_rows(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("sweep.csv")).unwrap();
    text.lines().map(|l| l.rsplit_once(',').unwrap().0.to_string()).collect()
}

#[test]
fn slurm_scripts_of_a_sweep_merge_into_the_whole_sweep() {
    let sweep = [
        "--graph",
        "star,circle",
        "--c2",
        "0.02,0.05",
        "--horizon-c2",
        "3",
        "--dt",
        "0.05",
        "--paths",
        "40",
        "--init",
        "gaussian:0.6",
    ];
    // The plot options reach the merge job, which draws the plot.
    let plot = ["--plot-eps", "0.1", "--format", "svg", "--width", "700"];
    let dir = tmp_absent("slurm-sweep");
    let d = dir.display().to_string();
    let mut args = vec!["slurm", "--shards", "3", "--backend", "cpu", "--out", &d, "sweep"];
    args.extend(sweep);
    args.extend(plot);
    let o = ensemble(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let script = std::fs::read_to_string(dir.join("shards.sbatch")).unwrap();
    assert!(
        script.contains(" sweep --graph star,circle") && script.contains("--resume"),
        "{script}"
    );
    let merge = std::fs::read_to_string(dir.join("merge.sbatch")).unwrap();
    assert!(
        merge.contains(" merge --plot-eps=1e-1 --format=svg --width=700 --height=560 "),
        "{merge}"
    );
    run_scripts(&dir, 3);
    // Rerunning a finished task runs no cell again.
    let o = Command::new("bash")
        .arg(dir.join("shards.sbatch"))
        .env("SLURM_ARRAY_TASK_ID", "1")
        .output()
        .unwrap();
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("0 run now"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    let whole = tmp_absent("slurm-sweep-whole");
    let w = whole.display().to_string();
    let mut args = vec!["sweep", "--backend", "cpu", "--quiet", "--out", &w];
    args.extend(sweep);
    args.extend(plot);
    assert!(ensemble(&args).status.success());
    assert_eq!(sweep_rows(&whole), sweep_rows(&dir.join("merged")));
    // The merged plot is the one the whole sweep drew: at ε = 0.1, as SVG, 700 wide.
    let svg = std::fs::read_to_string(dir.join("merged/sweep_plot.svg")).unwrap();
    assert!(svg.contains("width=\"700\""));
    assert!(!dir.join("merged/sweep_plot.png").exists());
    assert_eq!(
        std::fs::read(whole.join("sweep_plot.csv")).unwrap(),
        std::fs::read(dir.join("merged/sweep_plot.csv")).unwrap()
    );
    // The same sweep again into the same directory is fine; another grid there is
    // refused before the scripts change.
    let again = |grid: &[&str]| {
        ensemble(
            &[&["slurm", "--shards", "3", "--backend", "cpu", "--out", &d, "sweep"], grid].concat(),
        )
    };
    assert!(again(&sweep).status.success());
    let scripts = std::fs::read(dir.join("shards.sbatch")).unwrap();
    let other: Vec<&str> =
        sweep.iter().map(|a| if *a == "0.02,0.05" { "0.02,0.06" } else { a }).collect();
    let o = again(&other);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("shard-0 holds shard 0/3 of sweep ") && err.contains("not one of this sweep"),
        "{err}"
    );
    assert!(err.contains("(--c2: 0.02,0.05 there, 0.02,0.06 here), not one"), "{err}");
    assert_eq!(std::fs::read(dir.join("shards.sbatch")).unwrap(), scripts);

    // What cannot work is refused before anything is written, naming the option.
    let bad = |extra: &[&str], needle: &str| {
        let d = tmp_absent("slurm-sweep-bad").display().to_string();
        let mut args = vec!["slurm", "--shards", "3", "--out", &d];
        args.extend(extra);
        let o = ensemble(&args);
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains(needle), "expected '{needle}' in: {err}");
        assert!(!Path::new(&d).join("shards.sbatch").exists());
    };
    bad(&["sweep", "--c2", "0.01,0.02", "--out", "/tmp/x"], "--out among the sweep's options");
    bad(&["--paths", "10", "sweep", "--c2", "0.01,0.02,0.03"], "before `sweep`");
    bad(
        &["--plot", "sweep", "--c2", "0.01,0.02,0.03"],
        "--plot or figure options given before `sweep`",
    );
    bad(&["--width", "700", "sweep", "--c2", "0.01,0.02,0.03"], "after `sweep`");
    bad(
        &["--save-paths", "sweep", "--c2", "0.01,0.02,0.03", "--save-paths"],
        "--save-paths given both before and after `sweep`",
    );
    bad(&["sweep", "--c2", "0.01,0.02,0.03", "--width", "20"], "100 ..= 8000 pixels");
    bad(&["sweep", "--c2", "0.01,0.02"], "for a sweep of 2 cells");
    bad(&["sweep", "--c2", "0.01..x:3"], "--c2");
    bad(&["sweep", "--no-such-option", "1"], "--no-such-option");
    // The engine options before `sweep` reach its tasks; once, and as the backend takes them.
    bad(
        &["--batch", "5", "sweep", "--c2", "0.01,0.02,0.03", "--batch=6"],
        "--batch given both before and after `sweep`",
    );
    bad(
        &["--threads", "2", "sweep", "--c2", "0.01,0.02,0.03", "--threads", "3"],
        "--threads given both before and after `sweep`",
    );
    bad(&["--threads", "0", "sweep", "--c2", "0.01,0.02,0.03"], "invalid --threads: 0");
    bad(
        &["--save-every", "5", "sweep", "--c2", "0.01,0.02,0.03", "--save-every=6"],
        "--save-every given both before and after `sweep`",
    );
    bad(&["sweep", "--c2", "0.01,0.02,0.03", "--save-every", "-1"], "is negative");
    bad(
        &["--backend", "cpu", "sweep", "--c2", "0.01,0.02,0.03", "--adapter", "x"],
        "--adapter: 'x' with --backend cpu",
    );
    bad(
        &["--backend", "gpu", "--precision", "f64", "sweep", "--c2", "0.01,0.02,0.03"],
        "f64 with --backend gpu",
    );
    let d = tmp_absent("slurm-sweep-engine");
    let o = ensemble(&[
        "slurm",
        "--shards",
        "3",
        "--out",
        &d.display().to_string(),
        "--batch",
        "5",
        "--threads",
        "2",
        "--save-paths",
        "--save-every",
        "0.5",
        "sweep",
        "--c2",
        "0.01,0.02,0.03",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let script = std::fs::read_to_string(d.join("shards.sbatch")).unwrap();
    assert!(script.contains(" sweep --c2 0.01,0.02,0.03 --batch 5 --threads 2 --save-paths --save-every 0.5 --shard"), "{script}");
}

#[test]
#[cfg(unix)]
fn an_interrupted_shard_keeps_its_finished_paths_and_its_rerun_runs_the_others() {
    let (stopped, whole, merged) =
        (tmp_absent("shard-stopped"), tmp_absent("shard-whole"), tmp_absent("shard-merged"));
    let (s, w, m) =
        (stopped.display().to_string(), whole.display().to_string(), merged.display().to_string());
    let args = [
        "--paths",
        "3000",
        "--batch",
        "64",
        "--t-end",
        "200",
        "--backend",
        "cpu",
        "--save-paths",
        "--quiet",
        "--shard",
        "0/2",
    ];
    let shard_json = |d: &Path| -> serde_json::Value {
        let mut j: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("shard.json")).unwrap()).unwrap();
        j["wall_s"] = 0.into();
        j
    };
    // SIGTERM, as a Slurm time limit sends it: the finished batches are kept.
    let o = ensemble_signalled_when(&[&args[..], &["--out", &s]].concat(), libc::SIGTERM, |_| {
        temp_file_growing(&stopped, "paths.csv", 8192)
    });
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("rerun the task to run the others"), "{err}");
    let done = shard_json(&stopped)["paths_done"]
        .as_u64()
        .expect("paths_done in an interrupted shard.json");
    assert!(
        done > 0 && done < 1500 && done.is_multiple_of(64),
        "stopped after {done} paths: choose a shard the signal stops midway"
    );
    let rows = std::fs::read_to_string(stopped.join("paths.csv")).unwrap().lines().count() - 1;
    assert_eq!(rows as u64, done);
    // The merge refuses it, by name, before the missing shard 1 and before creating OUT.
    let o = ensemble(&["merge", &m, &s]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains(&format!("is shard 0/2, interrupted after {done} of its 1500 paths")),
        "{err}"
    );
    assert!(!merged.exists());
    // The rerun runs the other paths: the shard of an uninterrupted task, bit for bit.
    let (out, _) = ensemble_ok(&[&args[..], &["--out", &s]].concat());
    assert!(out.contains("paths 0..1500 done"), "{out}");
    ensemble_ok(&[&args[..], &["--out", &w]].concat());
    assert_eq!(shard_json(&stopped), shard_json(&whole));
    assert!(shard_json(&stopped).get("paths_done").is_none());
    assert!(
        std::fs::read(stopped.join("paths.csv")).unwrap()
            == std::fs::read(whole.join("paths.csv")).unwrap()
    );
}

/// A shard killed outright (a lost node: no handler runs) keeps what its last save of
/// progress held, and its rerun runs the other paths, to an uninterrupted shard.
#[test]
#[cfg(unix)]
fn a_shard_killed_outright_keeps_its_last_save_and_its_rerun_runs_the_others() {
    use std::os::unix::process::ExitStatusExt;
    let (killed, whole) = (tmp_absent("shard-killed"), tmp_absent("shard-killed-whole"));
    let (k, w) = (killed.display().to_string(), whole.display().to_string());
    let args = [
        "--paths",
        "3000",
        "--batch",
        "64",
        "--t-end",
        "200",
        "--backend",
        "cpu",
        "--save-paths",
        "--quiet",
        "--shard",
        "0/2",
    ];
    let shard_json = |d: &Path| -> serde_json::Value {
        let mut j: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("shard.json")).unwrap()).unwrap();
        j["wall_s"] = 0.into();
        j
    };
    let o = ensemble_signalled_when(
        &[&args[..], &["--out", &k, "--save-every", "0"]].concat(),
        libc::SIGKILL,
        |_| killed.join("shard.json").exists(),
    );
    assert_eq!(o.status.signal(), Some(libc::SIGKILL), "{}", String::from_utf8_lossy(&o.stderr));
    let done =
        shard_json(&killed)["paths_done"].as_u64().expect("paths_done in a saved shard.json");
    assert!(
        done > 0 && done < 1500 && done.is_multiple_of(64),
        "saved after {done} paths: choose a shard the kill stops midway"
    );
    let rows =
        std::fs::read_to_string(killed.join("paths.csv")).unwrap().lines().count() as u64 - 1;
    assert!(rows >= done, "{rows} rows for {done} paths");
    let (out, _) = ensemble_ok(&[&args[..], &["--out", &k]].concat());
    assert!(out.contains("paths 0..1500 done"), "{out}");
    ensemble_ok(&[&args[..], &["--out", &w]].concat());
    assert_eq!(shard_json(&killed), shard_json(&whole));
    assert!(
        std::fs::read(killed.join("paths.csv")).unwrap()
            == std::fs::read(whole.join("paths.csv")).unwrap()
    );
    assert_eq!(
        dir_contents(&killed).keys().collect::<Vec<_>>(),
        dir_contents(&whole).keys().collect::<Vec<_>>()
    );
}

#[cfg(unix)]
#[test]
fn an_interrupted_shard_that_cannot_continue_says_why_and_runs_again_from_the_start() {
    let (stopped, whole) = (tmp_absent("shard-restart"), tmp_absent("shard-restart-whole"));
    let (s, w) = (stopped.display().to_string(), whole.display().to_string());
    let args = [
        "--paths",
        "3000",
        "--batch",
        "64",
        "--t-end",
        "200",
        "--backend",
        "cpu",
        "--save-paths",
        "--shard",
        "0/2",
    ];
    let shard_json = |d: &Path| -> serde_json::Value {
        let mut j: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("shard.json")).unwrap()).unwrap();
        j["wall_s"] = 0.into();
        j
    };
    let stop = || {
        let o = ensemble_signalled_when(
            &[&args[..], &["--quiet", "--out", &s]].concat(),
            libc::SIGTERM,
            |_| temp_file_growing(&stopped, "paths.csv", 8192),
        );
        assert_eq!(o.status.code(), Some(1), "{}", String::from_utf8_lossy(&o.stderr));
        shard_json(&stopped)["paths_done"].as_u64().expect("an interrupted shard")
    };
    // Kept f32 paths cannot continue in f64: the rerun says so and runs every path.
    let done = stop();
    let (_, err) = ensemble_ok(&[&args[..], &["--precision", "f64", "--out", &s]].concat());
    assert!(
        err.contains(&format!("the {done} finished paths of interrupted shard 0/2 ran on cpu f32, this run on cpu f64, so its 1500 paths run again from the start")),
        "{err}"
    );
    ensemble_ok(&[&args[..], &["--precision", "f64", "--quiet", "--out", &w]].concat());
    assert_eq!(shard_json(&stopped), shard_json(&whole));
    assert!(
        std::fs::read(stopped.join("paths.csv")).unwrap()
            == std::fs::read(whole.join("paths.csv")).unwrap()
    );
    // Kept paths whose rows are gone cannot give a paths.csv: the same, with that reason.
    std::fs::remove_dir_all(&stopped).unwrap();
    let done = stop();
    std::fs::remove_file(stopped.join("paths.csv")).unwrap();
    let (_, err) = ensemble_ok(&[&args[..], &["--out", &s]].concat());
    assert!(
        err.contains(&format!(
            "the {done} finished paths of interrupted shard 0/2 have no paths.csv in {s}, so its 1500 paths run again from the start to write it"
        )),
        "{err}"
    );
    std::fs::remove_dir_all(&whole).unwrap();
    ensemble_ok(&[&args[..], &["--quiet", "--out", &w]].concat());
    assert_eq!(shard_json(&stopped), shard_json(&whole));
    assert!(
        std::fs::read(stopped.join("paths.csv")).unwrap()
            == std::fs::read(whole.join("paths.csv")).unwrap()
    );
}

#[test]
fn shards_whose_input_file_read_otherwise_are_refused_by_name() {
    let base = tmpdir("inputs");
    let edges = base.join("edges.txt");
    let (path_graph, star) = ("0 1\n1 2\n2 3\n3 4\n", "0 1\n0 2\n0 3\n0 4\n");
    let graph = format!("file:{}", edges.display());
    let shard = |k: u32, out: &Path| {
        let (spec, out) = (format!("{k}/2"), out.display().to_string());
        ensemble(&[
            "--graph",
            &graph,
            "--paths",
            "40",
            "--t-end",
            "5",
            "--backend",
            "cpu",
            "--quiet",
            "--shard",
            &spec,
            "--out",
            &out,
        ])
    };
    let (s0, s1, merged) = (base.join("s0"), base.join("s1"), base.join("merged"));
    std::fs::write(&edges, path_graph).unwrap();
    assert!(shard(0, &s0).status.success());
    std::fs::write(&edges, star).unwrap();
    assert!(shard(1, &s1).status.success());
    let merge = || {
        ensemble(&[
            "merge",
            "--quiet",
            merged.to_str().unwrap(),
            s0.to_str().unwrap(),
            s1.to_str().unwrap(),
        ])
    };
    // Two systems under one path: never merged into one.
    let o = merge();
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("ran the same options on input files that read otherwise")
            && err.contains(&format!("--graph {graph}: values ")),
        "{err}"
    );
    assert!(!merged.exists());
    // The shard's rerun does not take its kept statistics for the file as it reads now.
    let kept = std::fs::read(s0.join("shard.json")).unwrap();
    let o = shard(0, &s0);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("holds shard 0/2 of these options, whose input files read otherwise")
            && err.contains(" there, "),
        "{err}"
    );
    assert_eq!(kept, std::fs::read(s0.join("shard.json")).unwrap());
    // Nor does a Slurm job into a directory that holds it: the file is named.
    let job = base.join("job");
    std::fs::create_dir_all(job.join("shard-0")).unwrap();
    for f in std::fs::read_dir(&s0).unwrap().flatten() {
        std::fs::copy(f.path(), job.join("shard-0").join(f.file_name())).unwrap();
    }
    let o = ensemble(&[
        "slurm",
        "--graph",
        &graph,
        "--paths",
        "40",
        "--t-end",
        "5",
        "--shards",
        "2",
        "--out",
        job.to_str().unwrap(),
    ]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains(&format!("(--graph {graph}: values "))
            && err.contains(" there, ")
            && err.contains(" here), not one"),
        "{err}"
    );
    assert!(!job.join("shards.sbatch").exists());
    // Shards of one reading merge; they record what they read.
    std::fs::remove_dir_all(&s0).unwrap();
    assert!(shard(0, &s0).status.success());
    let j: serde_json::Value =
        serde_json::from_slice(&std::fs::read(s0.join("shard.json")).unwrap()).unwrap();
    assert_eq!(j["inputs"][0]["key"], "graph");
    assert_eq!(j["inputs"][0]["spec"], graph.as_str());
    // Edited since, the file would give the merge's baselines of another system.
    std::fs::write(&edges, path_graph).unwrap();
    let o = merge();
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("input files read otherwise now than when the shards ran")
            && err.contains(" in the shards, "),
        "{err}"
    );
    assert!(!merged.exists());
    // Comments and spacing are not values: as the shards read it again.
    std::fs::write(&edges, format!("# a star\n{}", star.replace(' ', "   "))).unwrap();
    assert!(merge().status.success());
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(merged.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s["inputs"], j["inputs"]);
    assert_eq!(s["scenario_hash"], j["scenario_hash"]);
}
