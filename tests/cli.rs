//! End-to-end tests of the `ensemble` command line.

mod common;
#[allow(unused_imports)]
use common::*;

use std::process::Command;

#[test]
fn small_run_prints_a_summary() {
    for backend in ["cpu", "reference"] {
        let o = ensemble(&[
            "--paths",
            "8",
            "--graph",
            "circle",
            "--t-end",
            "50",
            "--quiet",
            "--backend",
            backend,
        ]);
        let (out, err) = text(&o);
        assert!(o.status.success(), "{err}");
        assert!(out.contains("paths: 8 of 8, 0 failed"), "{out}");
        assert!(out.contains("ε = 0.01"), "{out}");
        assert!(out.contains("deterministic system"), "{out}");
        assert!(
            out.contains(if backend == "cpu" {
                "backend: cpu (f32"
            } else {
                "backend: cpu-reference (f64"
            }),
            "{out}"
        );
        if backend == "cpu" {
            // The instruction set the lane kernel ran on is named.
            let isa = formation_ensemble::cpu::lanes::Isa::detect().name();
            assert!(out.contains(&format!("backend: cpu (f32, {isa}, ")), "{out}");
        }
    }
}

#[test]
fn out_dir_holds_summary_json_and_csvs_with_documented_columns() {
    let dir = tmpdir("out");
    let d = dir.display().to_string();
    let o = ensemble(&[
        "--paths",
        "40",
        "--graph",
        "star",
        "--t-end",
        "100",
        "--checkpoints",
        "10",
        "--eps",
        "0.5,0.1",
        "--backend",
        "cpu",
        "--quiet",
        "--out",
        &d,
        "--save-paths",
    ]);
    let (_, err) = text(&o);
    assert!(o.status.success(), "{err}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    for key in [
        "schema",
        "program",
        "scenario",
        "scenario_hash",
        "backend",
        "run",
        "convergence",
        "final_phi",
        "collisions",
        "deterministic",
        "files",
    ] {
        assert!(json.get(key).is_some(), "summary.json lacks {key}");
    }
    assert_eq!(json["schema"], "formation-ensemble/summary/v1");
    assert_eq!(json["run"]["paths_completed"], 40);
    assert_eq!(json["run"]["partial"], false);
    assert_eq!(json["scenario"]["graph"], "star");
    for key in ["eps", "converged", "probability", "wilson95", "ever_reached", "first_hit_time"] {
        assert!(json["convergence"][0].get(key).is_some(), "convergence lacks {key}");
    }
    for key in ["min", "q05", "q25", "q50", "q75", "q95", "max", "mean"] {
        assert!(json["final_phi"][key].is_number(), "final_phi.{key}");
    }
    assert!(json["deterministic"]["runs"].as_array().unwrap().len() == 3);
    let ts = std::fs::read_to_string(dir.join("timeseries.csv")).unwrap();
    let mut lines = ts.lines();
    assert_eq!(
        lines.next().unwrap(),
        "t,paths,q05,q25,q50,q75,q95,mean,frac_below_0.5,frac_below_0.1"
    );
    assert_eq!(lines.count(), 11);
    let paths = std::fs::read_to_string(dir.join("paths.csv")).unwrap();
    let mut lines = paths.lines();
    assert_eq!(
        lines.next().unwrap(),
        "path,final_phi,hit_time_0.5,hit_time_0.1,min_edge_length,failed"
    );
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), 40);
    // paths.csv and summary.json tell the same story.
    let converged =
        rows.iter().filter(|r| r.split(',').nth(1).unwrap().parse::<f64>().unwrap() < 0.5).count();
    assert_eq!(json["convergence"][0]["converged"], converged as u64);
    // No temporary files are left behind.
    assert!(std::fs::read_dir(&dir).unwrap().all(|e| !e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .ends_with(".tmp")));
}

/// Every key path of a JSON value, as the schema doc names them: objects' keys joined
/// by `.`, `[]` after a key whose value is an array of objects (`convergence[].eps`).
fn key_paths(v: &serde_json::Value, at: &str, out: &mut std::collections::BTreeSet<String>) {
    let join = |k: &str| if at.is_empty() { k.to_string() } else { format!("{at}.{k}") };
    if let serde_json::Value::Object(m) = v {
        for (k, x) in m {
            match x {
                serde_json::Value::Array(items) if items.iter().any(|i| i.is_object()) => {
                    let p = join(&format!("{k}[]"));
                    out.insert(p.clone());
                    items.iter().for_each(|i| key_paths(i, &p, out));
                }
                _ => {
                    out.insert(join(k));
                    key_paths(x, &join(k), out);
                }
            }
        }
    }
}

/// `docs/output-formats.md`'s `summary.json` section names every key the file can hold: each key path is
/// the key of a row (`run.dt`) or a prefix of rows' keys (`run`), or a row's key is a
/// prefix of it and the row names the rest (`final_phi` … `q05`; `deterministic.runs[]` …
/// `near_collisions[]`, `edge`).
/// The runs between them write every optional part: the deterministic baseline, the
/// step-size check, paths.csv, and a step too long for the targets.
#[test]
fn every_key_of_summary_json_is_named_in_its_schema_doc() {
    let formats =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/output-formats.md"))
            .unwrap();
    let doc = formats
        .split("\n## `summary.json`")
        .nth(1)
        .and_then(|s| s.split("\n## ").next())
        .expect("a summary.json section");
    let rows: Vec<(Vec<String>, &str)> = doc
        .lines()
        .filter(|l| l.starts_with("| `"))
        .map(|l| {
            let key_cell = l.split(" | ").next().unwrap();
            (key_cell.split('`').skip(1).step_by(2).map(str::to_string).collect(), l)
        })
        .collect();
    let named = |path: &str| -> bool {
        // An object whose keys have rows of their own (`run` of `run.dt`) is named by them.
        if rows.iter().any(|(keys, _)| keys.iter().any(|k| k.starts_with(&format!("{path}.")))) {
            return true;
        }
        let parts: Vec<&str> = path.split('.').collect();
        (1..=parts.len()).any(|n| {
            let (prefix, rest) = (parts[..n].join("."), &parts[n..]);
            rows.iter().any(|(keys, row)| {
                keys.contains(&prefix) && rest.iter().all(|r| row.contains(&format!("`{r}`")))
            })
        })
    };
    let mut paths = std::collections::BTreeSet::new();
    let (a, b) = (tmpdir("schema-doc"), tmpdir("schema-doc-unstable"));
    let fixed = [
        "--paths",
        "20",
        "--graph",
        "circle",
        "--t-end",
        "20",
        "--dt",
        "0.02",
        "--dt-check",
        "--save-paths",
    ];
    let unstable = [
        "--paths",
        "4",
        "--graph",
        "star",
        "--agents",
        "40",
        "--targets",
        "random:3",
        "--init",
        "gaussian:0.01",
        "--t-end",
        "2",
        "--dt",
        "0.1",
    ];
    for (dir, args) in [(&a, &fixed[..]), (&b, &unstable[..])] {
        ensemble_ok(
            &[args, &["--backend", "cpu", "--quiet", "--out", &dir.display().to_string()]].concat(),
        );
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap())
                .unwrap();
        key_paths(&json, "", &mut paths);
    }
    for must in [
        "deterministic.runs[].near_collisions[].edge",
        "dt_check.rows[].moved",
        "unstable_step.dt_lambda_max",
        "files.paths",
    ] {
        assert!(paths.contains(must), "the runs wrote no {must}: {paths:?}");
    }
    let missing: Vec<&String> = paths.iter().filter(|p| !named(p)).collect();
    assert!(missing.is_empty(), "docs/output-formats.md does not name {missing:?}");
    // The check can fail: a key the doc does not have.
    assert!(!named("unstable_step.lambda_min") && !named("no_such_key"));
}

#[test]
fn same_seed_same_summary_on_any_thread_count_and_batch_size() {
    let mut seen = Vec::new();
    // 3100 paths: a 4096-path batch is accumulated in 2 or 3 parallel chunks, a 17-path
    // batch in one. The thread count from --threads or from RAYON_NUM_THREADS (which
    // --threads overrides).
    for (threads, batch, flag) in
        [("1", "3", true), ("2", "4096", false), ("3", "4096", true), ("2", "17", false)]
    {
        let dir = tmpdir(&format!("det-{threads}-{batch}"));
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_ensemble"));
        if flag {
            cmd.args(["--threads", threads]).env("RAYON_NUM_THREADS", "2");
        } else {
            cmd.env("RAYON_NUM_THREADS", threads);
        }
        let o = cmd
            .args([
                "--paths",
                "3100",
                "--t-end",
                "40",
                "--dt",
                "0.02",
                "--init",
                "gaussian:0.4",
                "--backend",
                "cpu",
                "--quiet",
                "--batch",
                batch,
                "--out",
                &dir.display().to_string(),
                "--save-paths",
            ])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let mut json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap())
                .unwrap();
        // Everything but the timing and the thread count in the description.
        let desc = json["backend"]["description"].as_str().unwrap().to_string();
        let says = if threads == "1" {
            ", 1 thread)".to_string()
        } else {
            format!(", {threads} threads)")
        };
        assert!(desc.ends_with(&says), "{desc}");
        json["run"]["wall_s"] = 0.into();
        json["run"]["path_steps_per_s"] = 0.into();
        json["backend"]["description"] = "".into();
        seen.push((
            json,
            std::fs::read_to_string(dir.join("timeseries.csv")).unwrap(),
            std::fs::read_to_string(dir.join("paths.csv")).unwrap(),
        ));
    }
    assert!(seen.windows(2).all(|w| w[0] == w[1]), "results depend on threads or batch size");
}

#[test]
fn scenario_files_presets_and_dump_round_trip() {
    let dir = tmpdir("scen");
    // The shipped scenario files are the presets.
    for name in ["paper-star", "paper-circle"] {
        let file = format!("{}/scenarios/{name}.toml", env!("CARGO_MANIFEST_DIR"));
        let a = ensemble(&["--scenario", &file, "--dump-scenario"]);
        let b = ensemble(&["--preset", name, "--dump-scenario"]);
        assert!(a.status.success() && b.status.success());
        assert_eq!(a.stdout, b.stdout, "{file} differs from --preset {name}");
        // Each key the dump prints is written out in the shipped file, so a reader sees
        // every setting (a key left to its default would hide it).
        let keys = |t: &str| -> Vec<String> {
            t.lines()
                .filter(|l| !l.starts_with('#'))
                .filter_map(|l| l.split_once(" = "))
                .map(|(k, _)| k.to_string())
                .collect()
        };
        let shipped = std::fs::read_to_string(&file).unwrap();
        assert_eq!(
            keys(&shipped),
            keys(&String::from_utf8_lossy(&b.stdout)),
            "{file} lacks a key --dump-scenario prints"
        );
    }
    // A dumped scenario repeats the run exactly; the command line overrides the file.
    let o = ensemble(&[
        "--graph",
        "tree",
        "--agents",
        "6",
        "--targets",
        "random:1.5",
        "--init",
        "box:2",
        "--dim",
        "3",
        "--c2",
        "0.01",
        "--dump-scenario",
    ]);
    let toml_text = String::from_utf8(o.stdout).unwrap();
    let file = dir.join("s.toml");
    std::fs::write(&file, &toml_text).unwrap();
    let again = ensemble(&["--scenario", &file.display().to_string(), "--dump-scenario"]);
    assert_eq!(String::from_utf8(again.stdout).unwrap(), toml_text);
    let over =
        ensemble(&["--scenario", &file.display().to_string(), "--c2", "0.5", "--dump-scenario"]);
    assert!(String::from_utf8(over.stdout).unwrap().contains("c2 = 0.5"));
    // A bad key names itself and its line.
    std::fs::write(&file, "paths = 10\ncooling = 3\n").unwrap();
    let o = ensemble(&["--scenario", &file.display().to_string()]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("cooling") && err.contains("line 2"), "{err}");
    // A file: path in a scenario file is read relative to the working directory, as on
    // the command line (not relative to the scenario file).
    std::fs::create_dir_all(dir.join("sub")).unwrap();
    std::fs::write(dir.join("edges.txt"), "0 1\n1 2\n2 3\n3 4\n").unwrap();
    std::fs::write(dir.join("sub/s.toml"), "graph = \"file:edges.txt\"\npaths = 4\nt_end = 1\n")
        .unwrap();
    let run_in = |cwd: &std::path::Path| {
        std::process::Command::new(env!("CARGO_BIN_EXE_ensemble"))
            .args([
                "--scenario",
                &dir.join("sub/s.toml").display().to_string(),
                "--backend",
                "cpu",
                "--quiet",
            ])
            .current_dir(cwd)
            .output()
            .unwrap()
    };
    let o = run_in(&dir);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = run_in(&dir.join("sub"));
    assert_eq!(o.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--graph: cannot read edges.txt"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn deterministic_run_reports_plateaus_and_near_collisions() {
    let o = ensemble(&["--graph", "star", "--schedule", "none", "--t-end", "50"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(out.contains("rk4     settles at Φ ="), "{out}");
    assert!(out.contains("dopri5  settles at Φ ="), "{out}");
    assert!(out.contains("came within"), "{out}");
    assert!(out.contains("depends on the integrator"), "{out}");
}

#[test]
fn bad_input_names_the_field_and_exits_2() {
    let dir = tmpdir("bad-input");
    let disconnected = dir.join("disc.edges");
    std::fs::write(&disconnected, "0 1\n2 3\n").unwrap();
    let out_of_range = dir.join("bad.edges");
    std::fs::write(&out_of_range, "0 1\n1 x\n").unwrap();
    let nan_init = dir.join("nan.txt");
    std::fs::write(&nan_init, "0 0\n1 1\nNaN 2\n3 3\n4 4\n").unwrap();
    let wrong_dim = dir.join("dim.txt");
    std::fs::write(&wrong_dim, "0 0 0\n1 1 1\n2 2 2\n3 3 3\n4 4 4\n").unwrap();
    let p = |x: &std::path::Path| x.display().to_string();
    let cases: Vec<(Vec<String>, &str)> = vec![
        (vec!["--graph".into(), "ring".into()], "--graph"),
        (vec!["--graph".into(), "star".into(), "--agents".into(), "1".into()], "--agents"),
        (vec!["--graph".into(), format!("file:{}", p(&disconnected))], "disconnected"),
        (vec!["--graph".into(), format!("file:{}", p(&out_of_range))], "line 2"),
        (vec!["--dt".into(), "0".into()], "--dt"),
        (vec!["--dt".into(), "-0.1".into()], "--dt"),
        (vec!["--paths".into(), "0".into()], "--paths"),
        (vec!["--init".into(), format!("file:{}", p(&nan_init))], "not a finite number"),
        (vec!["--init".into(), format!("file:{}", p(&wrong_dim))], "dimension is 2"),
        (
            vec![
                "--dim".into(),
                "4".into(),
                "--targets".into(),
                "random".into(),
                "--init".into(),
                "gaussian".into(),
            ],
            "--dim",
        ),
        (vec!["--eps".into(), "0.1,-2".into()], "--eps"),
        (vec!["--batch".into(), "0".into()], "--batch"),
        (
            vec!["--threads".into(), "0".into()],
            "invalid --threads: 0 (allowed: an integer from 1 to 4096",
        ),
        (vec!["--threads".into(), "4097".into()], "invalid --threads: 4097"),
        (
            vec![
                "sweep".into(),
                "--c2".into(),
                "0.1,0.2".into(),
                "--out".into(),
                p(&dir.join("no-sweep")),
                "--threads".into(),
                "0".into(),
            ],
            "invalid --threads: 0",
        ),
        (vec!["--rtol".into(), "2".into()], "--rtol"),
        (vec!["--preset".into(), "paper-triangle".into()], "--preset"),
        (vec!["--scheme".into(), "rk4".into()], "--scheme"),
        (vec!["--scenario".into(), "/no/such/file.toml".into()], "--scenario"),
        // Finite in f64, infinite in the f32 kernels: refused, not a panic.
        (
            vec![
                "--targets".into(),
                "polygon:1e39".into(),
                "--init".into(),
                "gaussian:1".into(),
                "--backend".into(),
                "cpu".into(),
            ],
            "--targets",
        ),
    ];
    for (args, needle) in cases {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = ensemble(&args);
        let (_, err) = text(&o);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: expected '{needle}' in: {err}");
    }
    // The sweep refused for its --threads wrote nothing.
    assert!(!dir.join("no-sweep").exists());
}

#[test]
fn help_lists_every_option_with_its_default() {
    let o = ensemble(&["--help"]);
    let (out, _) = text(&o);
    for opt in [
        "--paths",
        "--graph",
        "--agents",
        "--dim",
        "--targets",
        "--init",
        "--c1",
        "--c2",
        "--schedule",
        "--t-end",
        "--dt",
        "--seed",
        "--eps",
        "--backend",
        "--out",
        "--quiet",
    ] {
        assert!(out.contains(opt), "--help lacks {opt}");
    }
    assert!(
        out.contains("[default: 0.5]")
            && out.contains("[default: 0.001]")
            && out.contains("[default: circle]")
    );
}

/// A circle near its target with little noise: no path nears a collision, so `verify`
/// checks path by path.
const NEAR_TARGET: [&str; 10] = [
    "--graph",
    "circle",
    "--init",
    "gaussian:0.05",
    "--c1",
    "0.1",
    "--t-end",
    "50",
    "--dt",
    "0.05",
];

#[test]
#[cfg(feature = "gpu")]
fn verify_passes_away_from_collisions_and_fails_an_impossible_tolerance() {
    if test_context().is_none() {
        return;
    }
    let mut base = vec!["verify", "--backend", "gpu", "--paths", "64"];
    base.extend(NEAR_TARGET);
    let o = ensemble(&base);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}{err}");
    assert!(out.contains("check: pathwise") && out.contains("agreement: PASS"), "{out}");
    assert!(out.contains("bit-identical"), "{out}");
    let mut strict = base.to_vec();
    strict.extend(["--tolerance", "1e-12"]);
    let o = ensemble(&strict);
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{out}{err}");
    assert!(out.contains("FAIL: Φ deviates"), "{out}");
}

#[test]
#[cfg(feature = "gpu")]
fn gpu_backend_runs_and_names_its_adapter() {
    if test_context().is_none() {
        return;
    }
    let o = ensemble(&["--paths", "100", "--t-end", "20", "--backend", "gpu"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(out.contains("backend: gpu: "), "{out}{err}");
    let o = ensemble(&["--paths", "10", "--t-end", "5", "--adapter", "no-such-adapter-xyz"]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("--adapter"), "{err}");
}

#[test]
fn dt_check_reports_a_step_size_that_moves_the_answer_and_one_that_does_not() {
    // A coarse dt on the star: halving it moves p well beyond the intervals (z ≈ −5).
    let dir = tmpdir("dtcheck");
    let o = ensemble(&[
        "--graph",
        "star",
        "--paths",
        "400",
        "--t-end",
        "1000",
        "--dt",
        "0.2",
        "--c2",
        "0.005",
        "--eps",
        "0.1,0.05",
        "--dt-check",
        "--quiet",
        "--backend",
        "cpu",
        "--out",
        &dir.display().to_string(),
    ]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(out.contains("MOVED") && out.contains("not converged in dt"), "{out}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    assert_eq!(json["dt_check"]["stable"], false);
    assert_eq!(json["dt_check"]["rows"].as_array().unwrap().len(), 2);
    // Near the target with little noise every path converges at both steps.
    let o = ensemble(&[
        "--paths",
        "64",
        "--t-end",
        "20",
        "--init",
        "gaussian:0.02",
        "--c1",
        "0.01",
        "--eps",
        "1",
        "--dt-check",
        "--quiet",
        "--backend",
        "cpu",
    ]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(out.contains("did not move"), "{out}");
}

/// `--scheme` reaches the kernels and the files: the scenario line and summary.json name
/// it, a different scheme gives different numbers from the same noise, and the
/// step-size check reruns the same scheme at dt/2.
#[test]
fn scheme_is_recorded_and_changes_the_paths() {
    let dir = tmpdir("scheme");
    let run = |scheme: &str, extra: &[&str]| {
        let out = dir.join(scheme);
        let mut args = vec![
            "--graph",
            "star",
            "--paths",
            "200",
            "--t-end",
            "200",
            "--dt",
            "0.05",
            "--c2",
            "0.02",
            "--eps",
            "0.1,0.05",
            "--scheme",
            scheme,
            "--quiet",
            "--backend",
            "cpu",
        ];
        args.extend(extra);
        let out_s = out.display().to_string();
        args.extend(["--out", &out_s]);
        let o = ensemble(&args);
        let (stdout, err) = text(&o);
        assert!(o.status.success(), "{scheme}: {err}");
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap())
                .unwrap();
        (stdout, json)
    };
    let (em_out, em) = run("em", &[]);
    let (lm_out, lm) = run("lm", &["--dt-check"]);
    assert!(em_out.contains("scheme em,") && lm_out.contains("scheme lm,"), "{em_out}\n{lm_out}");
    assert_eq!(em["scenario"]["scheme"], "em");
    assert_eq!(lm["scenario"]["scheme"], "lm");
    assert_ne!(em["final_phi"], lm["final_phi"], "the scheme changed nothing");
    assert!(lm["dt_check"]["rows"].as_array().is_some_and(|r| r.len() == 2), "{}", lm["dt_check"]);
    // Scenario files take the key too.
    let toml = dir.join("s.toml");
    std::fs::write(&toml, "scheme = \"heun\"\ngraph = \"star\"\n").unwrap();
    let (out, _) = ensemble_ok(&[
        "--scenario",
        &toml.display().to_string(),
        "--paths",
        "8",
        "--t-end",
        "5",
        "--quiet",
        "--backend",
        "cpu",
    ]);
    assert!(out.contains("scheme heun,"), "{out}");
}

/// `ensemble verify` compares each scheme's CPU f32 run with the f64 reference of the
/// same scheme.
#[test]
fn verify_passes_for_every_scheme_on_the_cpu() {
    for scheme in ["em", "lm", "heun", "lm-heun"] {
        let mut args =
            vec!["verify", "--backend", "cpu", "--paths", "32", "--scheme", scheme, "--quiet"];
        args.extend(NEAR_TARGET);
        let (out, _) = ensemble_ok(&args);
        assert!(
            out.contains("check: pathwise") && out.contains("agreement: PASS"),
            "{scheme}: {out}"
        );
        assert!(out.contains(&format!("scheme {scheme},")), "{scheme}: {out}");
    }
}

/// `verify --backend reference` would compare the reference with itself: refused, naming
/// the backends it takes, before anything runs.
#[test]
fn verify_refuses_the_reference_against_itself() {
    let o = Command::new(env!("CARGO_BIN_EXE_ensemble"))
        .args(["verify", "--backend", "reference", "--paths", "4"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("invalid --backend: reference with verify")
            && err.contains("(allowed: auto, gpu or cpu"),
        "{err}"
    );
    assert!(o.stdout.is_empty(), "nothing ran: {}", String::from_utf8_lossy(&o.stdout));
}

/// Without a desktop session (no `XDG_RUNTIME_DIR`: containers, ssh, Slurm), looking for
/// an adapter prints nothing of Mesa's device-selection layer, whose failed attempt to
/// reach a Wayland compositor would print `error: XDG_RUNTIME_DIR is invalid or not set`
/// twice (lines that read as this program's errors).
/// The test processes quiet the layer by the binary's rule before main (the in-process
/// GPU tests would otherwise print its error once per context): without a session one of
/// the variables that configure it is set here.
#[test]
#[cfg(feature = "gpu")]
fn the_test_processes_quiet_the_device_select_layer_as_the_binary_does() {
    let session =
        std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|d| d.to_string_lossy().starts_with('/'));
    let configured = ["NODEVICE_SELECT", "MESA_VK_DEVICE_SELECT", "DRI_PRIME"]
        .iter()
        .any(|v| std::env::var_os(v).is_some());
    assert!(
        session || configured,
        "no desktop session, yet the device-select layer is left on in this test process"
    );
}

#[test]
fn no_stray_layer_errors_without_a_desktop_session() {
    let layer = ["/usr/share/vulkan/implicit_layer.d", "/etc/vulkan/implicit_layer.d"]
        .iter()
        .any(|d| std::path::Path::new(d).join("VkLayer_MESA_device_select.json").exists());
    if !layer {
        println!(
            "note: Mesa's device-select layer is not installed here, so it cannot print anything"
        );
    }
    for args in [&["adapters"][..], &["--paths", "8", "--t-end", "1", "--quiet"]] {
        let o = Command::new(env!("CARGO_BIN_EXE_ensemble"))
            .args(args)
            .env_remove("XDG_RUNTIME_DIR")
            .env_remove("NODEVICE_SELECT")
            .env_remove("MESA_VK_DEVICE_SELECT")
            .env_remove("DRI_PRIME")
            .output()
            .unwrap();
        let (_, err) = text(&o);
        assert!(o.status.success(), "{args:?}: {err}");
        assert!(!err.contains("XDG_RUNTIME_DIR"), "{args:?} printed the layer's error: {err}");
    }
}

/// Numbers far from 1 print in exponent form wherever a run shows them — the scenario
/// line (c1, c2, dt), the ε and near-collision lines, the step-size check and the
/// figures' captions and legends — not as 0.000…01 with fifty zeros.
#[test]
fn numbers_far_from_one_print_in_exponent_form() {
    let dir = tmp_absent("exponent-form");
    let d = dir.display().to_string();
    let (out, err) = ensemble_ok(&[
        "--paths",
        "8",
        "--t-end",
        "0.1",
        "--dt",
        "1e-5",
        "--c1",
        "1e-9",
        "--c2",
        "1e20",
        "--eps",
        "1e-30,0.1",
        "--collision-threshold",
        "1e-20",
        "--dt-check",
        "--out",
        &d,
        "--plot",
        "--format",
        "svg",
    ]);
    assert!(out.contains("(c1 = 1e-9, c2 = 1e20), T = 0.1, dt = 1e-5, scheme"), "{out}");
    assert!(out.contains("  ε = 1e-30 ") && out.contains("(an edge shorter than 1e-20)"), "{out}");
    assert!(out.contains("step-size check: dt = 1e-5 against dt/2 = 5e-6"), "{out}");
    assert!(err.contains("rerunning at dt = 5e-6"), "{err}");
    let svgs: String = std::fs::read_dir(&*dir)
        .unwrap()
        .flatten()
        .filter(|e| e.path().extension().is_some_and(|x| x == "svg"))
        .map(|e| std::fs::read_to_string(e.path()).unwrap())
        .collect();
    assert!(
        svgs.contains("c1 = 1e-9, c2 = 1e20")
            && svgs.contains("dt = 1e-5")
            && svgs.contains("ε = 1e-30"),
        "captions and legends"
    );
    assert!(!format!("{out}{err}{svgs}").contains("0000000000"), "{out}{err}");
}

/// The noise-free report has no files and no step-size check: where they are asked for
/// (--out, --shard, --dt-check) the run is an ensemble, whose summary ends with the
/// report, and its files are written (they were silently not, exit 0).
#[test]
fn a_noise_free_run_asked_for_files_runs_as_an_ensemble_and_writes_them() {
    let quick =
        ["--graph", "star", "--schedule", "none", "--t-end", "5", "--dt", "0.05", "--paths", "8"];
    let dir = tmp_absent("noise-free-out");
    let d = dir.display().to_string();
    let mut args = quick.to_vec();
    args.extend(["--out", &d, "--plot", "--format", "svg"]);
    let (out, _) = ensemble_ok(&args);
    assert!(
        out.contains("paths: 8 of 8, 0 failed") && out.contains("rk4     settles at Φ ="),
        "{out}"
    );
    for f in ["summary.json", "timeseries.csv", "stats.json", "phi_band.svg"] {
        assert!(dir.join(f).is_file(), "{f} not written");
    }
    let shard = tmp_absent("noise-free-shard");
    let s = shard.display().to_string();
    let mut args = quick.to_vec();
    args.extend(["--shard", "1/2", "--out", &s]);
    ensemble_ok(&args);
    assert!(shard.join("shard.json").is_file(), "shard.json not written");
    let mut args = quick.to_vec();
    args.push("--dt-check");
    let (out, _) = ensemble_ok(&args);
    assert!(out.contains("step-size check: dt = 0.05 against dt/2 = 0.025"), "{out}");
    // Alone it is the report, as before.
    let (out, _) = ensemble_ok(&quick);
    assert!(
        out.starts_with("scenario:")
            && out.contains("deterministic system (no noise):")
            && !out.contains("paths: 8"),
        "{out}"
    );
}

/// One path is one path in the summary's sentences.
#[test]
fn one_path_is_counted_in_the_singular() {
    let (out, _) = ensemble_ok(&[
        "--paths",
        "1",
        "--t-end",
        "2",
        "--dt",
        "0.05",
        "--eps",
        "5,1",
        "--collision-threshold",
        "1",
        "--quiet",
    ]);
    assert!(
        out.contains("(10/50/90%, 1 path got there)") && out.contains("): 1 path (100.0%);"),
        "{out}"
    );
    // And in the notices of run and figure.
    let (out, err) =
        ensemble_ok(&["--paths", "1", "--t-end", "0.05", "--dt", "0.05", "--backend", "cpu"]);
    assert!(
        err.contains("running 1 path × 1 step on cpu") && out.contains(", 0 failed; 1 step each;"),
        "{out}{err}"
    );
    let dir = tmp_absent("one-path-figure");
    let d = dir.display().to_string();
    let (_, err) = ensemble_ok(&[
        "figure",
        "paper-star",
        "--paths",
        "1",
        "--dt",
        "1",
        "--backend",
        "cpu",
        "--format",
        "svg",
        "--out",
        &d,
    ]);
    assert!(err.contains("figure paper-star: 1 path × 5000 steps on cpu"), "{err}");
    let svg = std::fs::read_to_string(dir.join("paper-star.svg")).unwrap();
    assert!(svg.contains("T = 5000, 1 path, seed 1"), "the caption counts one path");
    // A small sweep's estimate in digits and words ("4.000e1 path-steps, about 0 s").
    let sweep = tmp_absent("one-path-sweep");
    let d = sweep.display().to_string();
    let (_, err) = ensemble_ok(&[
        "sweep",
        "--preset",
        "paper-circle",
        "--paths",
        "1",
        "--t-end",
        "1",
        "--dt",
        "0.05",
        "--c2",
        "0.1,0.2",
        "--backend",
        "cpu",
        "--out",
        &d,
    ]);
    assert!(err.contains("sweep: 2 cells, 40 path-steps, under a second on cpu"), "{err}");
}
