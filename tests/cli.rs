//! End-to-end tests of the `ensemble` command line.

use std::process::{Command, Output};

fn ensemble(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_ensemble"))
        .args(args)
        .output()
        .expect("run ensemble")
}

fn text(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn small_run_prints_a_summary() {
    let o = ensemble(&[
        "--paths",
        "8",
        "--graph",
        "circle",
        "--t-end",
        "50",
        "--quiet",
        "--backend",
        "cpu",
    ]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(out.contains("8 paths, 0 failed"), "{out}");
    assert!(out.contains("ε = 0.01"), "{out}");
    assert!(out.contains("deterministic system"), "{out}");
}

#[test]
fn deterministic_run_reports_plateaus_and_near_collisions() {
    let o = ensemble(&["--graph", "star", "--schedule", "none", "--t-end", "50"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(out.contains("rk4     settles at Φ ="), "{out}");
    assert!(out.contains("came within"), "{out}");
    assert!(out.contains("depends on the integrator"), "{out}");
}

#[test]
fn bad_input_names_the_field_and_exits_2() {
    let dir = std::env::temp_dir().join(format!("fe-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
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
        (
            vec![
                "--graph".into(),
                "star".into(),
                "--agents".into(),
                "1".into(),
            ],
            "--agents",
        ),
        (
            vec!["--graph".into(), format!("file:{}", p(&disconnected))],
            "disconnected",
        ),
        (
            vec!["--graph".into(), format!("file:{}", p(&out_of_range))],
            "line 2",
        ),
        (vec!["--dt".into(), "0".into()], "--dt"),
        (vec!["--dt".into(), "-0.1".into()], "--dt"),
        (vec!["--paths".into(), "0".into()], "--paths"),
        (
            vec!["--init".into(), format!("file:{}", p(&nan_init))],
            "not a finite number",
        ),
        (
            vec!["--init".into(), format!("file:{}", p(&wrong_dim))],
            "dimension is 2",
        ),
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
    ];
    for (args, needle) in cases {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = ensemble(&args);
        let (_, err) = text(&o);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(
            err.contains(needle),
            "{args:?}: expected '{needle}' in: {err}"
        );
    }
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

#[test]
fn verify_passes_away_from_collisions_and_fails_an_impossible_tolerance() {
    if formation_ensemble::gpu::test_context().is_none() {
        return;
    }
    let base = [
        "verify",
        "--paths",
        "64",
        "--graph",
        "circle",
        "--init",
        "gaussian:0.05",
        "--c1",
        "0.1",
        "--t-end",
        "50",
    ];
    let o = ensemble(&base);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}{err}");
    assert!(
        out.contains("check: Pathwise") && out.contains("agreement: PASS"),
        "{out}"
    );
    assert!(out.contains("bit-identical"), "{out}");
    let mut strict = base.to_vec();
    strict.extend(["--tolerance", "1e-12"]);
    let o = ensemble(&strict);
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{out}{err}");
    assert!(out.contains("FAIL: Φ deviates"), "{out}");
}

#[test]
fn gpu_backend_runs_and_names_its_adapter() {
    if formation_ensemble::gpu::test_context().is_none() {
        return;
    }
    let o = ensemble(&["--paths", "100", "--t-end", "20", "--backend", "gpu"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("adapter:") && out.contains("backend gpu"),
        "{out}{err}"
    );
    let o = ensemble(&[
        "--paths",
        "10",
        "--t-end",
        "5",
        "--adapter",
        "no-such-adapter-xyz",
    ]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("--adapter"), "{err}");
}
