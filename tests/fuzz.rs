//! No input file may panic the program: the readers of `shard.json` (and the merge),
//! `stats.json` / `summary.json` / `timeseries.csv` (the figures' inputs), `sweep.csv`
//! (resume and merge), scenario TOML and graph and position files get truncated, mutated
//! and random inputs from a fixed seed, and must answer every one with `Ok` or a clean
//! error.

mod common;
use common::*;

use formation_ensemble::model::formation::parse_positions;
use formation_ensemble::model::Graph;
use formation_ensemble::rundir::RunDir;
use formation_ensemble::scenario::Scenario;
use formation_ensemble::shard::{merge, read_shard};
use formation_ensemble::sweep::read_sweep;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

/// Mutations per reader.
const MUTATIONS: usize = 2000;

/// A damaged copy of `text`: cut short, bytes flipped, digits replaced, pieces deleted,
/// duplicated or inserted, or random bytes — as valid UTF-8 where the reader takes text.
fn mutate(text: &[u8], r: &mut StdRng) -> Vec<u8> {
    let mut t = text.to_vec();
    let n = r.random_range(1..=4);
    for _ in 0..n {
        if t.is_empty() {
            t.push(r.random());
            continue;
        }
        let at = r.random_range(0..t.len());
        match r.random_range(0..8) {
            0 => t.truncate(at),
            1 => t[at] ^= 1 << r.random_range(0..8),
            2 => t[at] = b"0123456789-.e"[r.random_range(0..13)],
            3 => {
                let end = (at + r.random_range(1..64)).min(t.len());
                t.drain(at..end);
            }
            4 => {
                let end = (at + r.random_range(1..64)).min(t.len());
                let piece = t[at..end].to_vec();
                t.splice(at..at, piece);
            }
            5 => {
                let digits: String = (0..r.random_range(1..12))
                    .map(|_| char::from(b'0' + r.random_range(0..10u8)))
                    .collect();
                t.splice(at..at, digits.bytes());
            }
            6 => t.insert(
                at,
                [b',', b'\n', b'{', b'}', b'[', b']', b'"', b':', b' '][r.random_range(0..9)],
            ),
            _ => t = (0..r.random_range(0..200)).map(|_| r.random()).collect(),
        }
    }
    t
}

fn text_of(bytes: Vec<u8>) -> String {
    String::from_utf8_lossy(&bytes).into_owned()
}

/// Runs `f` on `MUTATIONS` mutations of `seed_text`; fails on the first panic, naming
/// the input.
fn fuzz(name: &str, seed_text: &[u8], seed: u64, mut f: impl FnMut(&[u8])) {
    let mut r = StdRng::seed_from_u64(seed);
    for k in 0..MUTATIONS {
        let input = mutate(seed_text, &mut r);
        let out = catch_unwind(AssertUnwindSafe(|| f(&input)));
        assert!(
            out.is_ok(),
            "{name}: mutation {k} panicked on input {:?}",
            String::from_utf8_lossy(&input)
        );
    }
}

const SMALL: [&str; 14] = [
    "--paths",
    "30",
    "--graph",
    "star",
    "--init",
    "gaussian:0.5",
    "--dt",
    "0.05",
    "--t-end",
    "5",
    "--checkpoints",
    "2",
    "--backend",
    "cpu",
];

#[test]
fn shard_files_never_panic_the_merge() {
    let base = tmpdir("fuzz-shard");
    let dirs: Vec<std::path::PathBuf> = (0..3).map(|k| base.join(format!("s{k}"))).collect();
    for (k, d) in dirs.iter().enumerate() {
        let mut args = SMALL.to_vec();
        let (spec, out) = (format!("{k}/3"), d.display().to_string());
        args.extend(["--quiet", "--shard", &spec, "--out", &out]);
        ensemble_ok(&args);
    }
    let good: Vec<_> = dirs.iter().map(|d| (d.clone(), read_shard(d).unwrap())).collect();
    assert!(merge(&good).is_ok());
    let original = std::fs::read(dirs[1].join("shard.json")).unwrap();
    let bad = base.join("bad");
    std::fs::create_dir_all(&bad).unwrap();
    let mut refused = 0;
    fuzz("shard.json", &original, 1, |input| {
        std::fs::write(bad.join("shard.json"), input).unwrap();
        if let Ok(s) = read_shard(&bad) {
            let set = vec![good[0].clone(), (bad.clone(), s), good[2].clone()];
            refused += merge(&set).is_err() as usize;
        } else {
            refused += 1;
        }
    });
    assert!(refused > MUTATIONS / 2, "only {refused} of {MUTATIONS} damaged shards refused");
}

#[test]
fn run_directory_files_never_panic_the_readers() {
    let dir = tmpdir("fuzz-run");
    let d = dir.display().to_string();
    let mut args = SMALL.to_vec();
    args.extend(["--quiet", "--out", &d]);
    ensemble_ok(&args);
    let rd = RunDir::open(&dir, "plot DIR").unwrap();
    for (file, seed) in [("stats.json", 2u64), ("summary.json", 3), ("timeseries.csv", 4)] {
        let original = std::fs::read(dir.join(file)).unwrap();
        fuzz(file, &original, seed, |input| {
            std::fs::write(dir.join(file), input).unwrap();
            if let Ok(acc) = rd.read_stats() {
                // What the figures compute from it.
                let _ = formation_ensemble::figures::hit_time_bars(&acc, "");
                let _ = formation_ensemble::figures::final_phi_bars(&acc, "");
                let _ = (acc.final_quantiles(), acc.min_edge_quantiles());
                for k in 0..acc.eps.len() {
                    let _ = (acc.convergence(k), acc.hit_time_quantiles(k));
                }
            }
            if let Ok(s) = rd.read_summary() {
                let _ = formation_ensemble::report::summary_text(&s);
            }
            let _ = rd.read_timeseries();
        });
        std::fs::write(dir.join(file), &original).unwrap();
    }
}

#[test]
fn sweep_csv_never_panics_resume_or_merge() {
    let dir = tmp_absent("fuzz-sweep");
    let d = dir.display().to_string();
    let mut args = vec![
        "sweep",
        "--paths",
        "16",
        "--graph",
        "star,circle",
        "--c1",
        "0.3,0.5",
        "--init",
        "gaussian:0.5",
        "--dt",
        "0.05",
    ];
    args.extend(["--t-end", "5"]);
    args.extend(["--checkpoints", "2", "--backend", "cpu", "--quiet", "--out", &d]);
    ensemble_ok(&args);
    let original = std::fs::read(dir.join("sweep.csv")).unwrap();
    let copy = dir.join("copy.csv");
    fuzz("sweep.csv", &original, 5, |input| {
        std::fs::write(&copy, input).unwrap();
        let _ = read_sweep(&copy);
    });
    // The sweep's plot, as `ensemble plot DIR` draws it from whatever sweep.csv holds.
    let grid = formation_ensemble::sweep::read_meta(&dir, "DIR").unwrap().grid().unwrap();
    let opts = formation_ensemble::plot::FigureOptions {
        width: 200,
        height: 150,
        format: formation_ensemble::plot::Format::Svg,
    };
    fuzz("sweep.csv plot", &original, 9, |input| {
        std::fs::write(dir.join("sweep.csv"), input).unwrap();
        let _ = formation_ensemble::figures::plot_sweep(&dir, &grid, None, &opts);
    });
}

#[test]
fn scenario_graph_and_position_files_never_panic() {
    let toml = Scenario {
        paths: 100,
        graph: "tree".parse().unwrap(),
        agents: Some(7),
        init: "gaussian:0.3".parse().unwrap(),
        ..Scenario::default()
    }
    .to_toml();
    let p = Path::new("x.toml");
    fuzz("scenario TOML", toml.as_bytes(), 6, |input| {
        if let Ok(s) = Scenario::from_toml_str(&text_of(input.to_vec()), p) {
            // Resolving allocates per agent; keep the fuzz quick.
            if s.agents.unwrap_or(5) <= 10_000 {
                let _ = s.resolve();
            }
        }
    });
    let edges = b"# a graph\n0 1\n1 2\n2 3\n3 0\n1 4\n";
    fuzz("graph file", edges, 7, |input| {
        let _ = Graph::parse_edge_list(&text_of(input.to_vec()), Path::new("g.edges"));
    });
    let positions = b"0 0\n1 1\n-1 1\n1 -1\n-1 -1\n";
    fuzz("position file", positions, 8, |input| {
        let _ = parse_positions(
            "--init",
            &text_of(input.to_vec()),
            Path::new("p.txt"),
            Some(5),
            Some(2),
        );
    });
}
