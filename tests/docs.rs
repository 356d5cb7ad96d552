//! The README and `docs/` name only what exists: every test (or field) they cite by name
//! is in the source, every command-line option they mention is one that `ensemble` (or,
//! for the few they name, cargo, `sbatch` or the throughput bench) takes, and every
//! `ensemble SUBCOMMAND` they show is one it has.

use std::collections::BTreeSet;
use std::path::Path;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The README and the Markdown files under `docs/`.
fn docs() -> Vec<(String, String)> {
    let mut files = vec![root().join("README.md")];
    let mut under: Vec<_> = std::fs::read_dir(root().join("docs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "md"))
        .collect();
    under.sort();
    files.extend(under);
    files
        .into_iter()
        .map(|p| {
            (
                p.strip_prefix(root()).unwrap().display().to_string(),
                std::fs::read_to_string(&p).unwrap(),
            )
        })
        .collect()
}

/// Every `.rs` file below `dir`, concatenated, but for this one (whose examples and
/// made-up names would count as found).
fn sources_below(dir: &Path, out: &mut String) {
    let mut entries: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            sources_below(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") && !p.ends_with("tests/docs.rs") {
            out.push_str(&std::fs::read_to_string(&p).unwrap());
        }
    }
}

/// The backticked names in `text` that look like a test's or a field's: lower-case
/// words joined by at least two underscores (`power_iteration_finds_the_largest_rate`,
/// `dt_lambda_max`).
fn cited_names(text: &str) -> BTreeSet<String> {
    text.split('`')
        .skip(1)
        .step_by(2)
        .filter(|s| {
            s.split('_').count() >= 3
                && s.split('_').all(|w| {
                    !w.is_empty() && w.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit())
                })
                && s.starts_with(|c: char| c.is_ascii_lowercase())
        })
        .map(str::to_string)
        .collect()
}

/// Whether `name` occurs in `source` as a whole identifier.
fn occurs(source: &str, name: &str) -> bool {
    source.match_indices(name).any(|(i, _)| {
        let ident = |c: char| c.is_ascii_alphanumeric() || c == '_';
        !source[..i].ends_with(ident) && !source[i + name.len()..].starts_with(ident)
    })
}

#[test]
fn every_test_and_field_the_docs_name_is_in_the_source() {
    let mut source = String::new();
    for dir in ["src", "tests", "benches"] {
        sources_below(&root().join(dir), &mut source);
    }
    let mut missing = Vec::new();
    let mut cited = 0;
    for (file, text) in docs() {
        for name in cited_names(&text) {
            cited += 1;
            if !occurs(&source, &name) {
                missing.push(format!("{file}: {name}"));
            }
        }
    }
    assert!(cited > 40, "only {cited} names found: the pattern no longer matches the docs");
    assert!(missing.is_empty(), "named in the docs but not in the source: {missing:?}");
    // The check can fail: a name that is not there, and a name inside a longer one.
    assert!(!occurs(&source, "no_such_test_anywhere"));
    assert!(!occurs("fn a_b_c_d() {}", "a_b_c"));
}

/// The long options in `text`: `--name` not preceded by a word character or a dash.
fn long_options(text: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    for (i, _) in text.match_indices("--") {
        if text[..i].ends_with(|c: char| c.is_alphanumeric() || c == '-' || c == '_') {
            continue;
        }
        let name: String = text[i + 2..]
            .chars()
            .take_while(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || *c == '-')
            .collect();
        if name.starts_with(|c: char| c.is_ascii_lowercase()) {
            out.insert(format!("--{}", name.trim_end_matches('-')));
        }
    }
    out
}

/// `ensemble` and every subcommand's help, concatenated.
fn every_help() -> String {
    let mut help = String::new();
    for sub in [
        &[][..],
        &["run"],
        &["verify"],
        &["plot"],
        &["figure"],
        &["sweep"],
        &["merge"],
        &["slurm"],
        &["slurm", "sweep"],
        &["adapters"],
    ] {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_ensemble"))
            .args(sub)
            .arg("--help")
            .output()
            .unwrap();
        assert!(o.status.success(), "{sub:?} --help");
        help.push_str(&String::from_utf8_lossy(&o.stdout));
    }
    help
}

#[test]
fn every_option_the_docs_mention_is_taken_by_the_command_that_takes_it() {
    let taken = long_options(&every_help());
    assert!(
        taken.contains("--paths") && taken.contains("--dt-check") && taken.contains("--horizon-c2"),
        "{taken:?}"
    );
    // The other programs' options the documents name: cargo's and sbatch's, and the
    // throughput bench's (which its source must take).
    let cargo_and_sbatch = [
        "--release",
        "--all-targets",
        "--bench",
        "--test",
        "--no-default-features",
        "--path",
        "--check",
        "--array",
        "--dependency",
        "--chdir",
    ];
    let bench = std::fs::read_to_string(root().join("benches/throughput.rs")).unwrap();
    let mut unknown = Vec::new();
    for (file, text) in docs() {
        for o in long_options(&text) {
            if !taken.contains(&o)
                && !cargo_and_sbatch.contains(&o.as_str())
                && !bench.contains(&format!("\"{o}\""))
            {
                unknown.push(format!("{file}: {o}"));
            }
        }
    }
    assert!(unknown.is_empty(), "the docs mention options nothing takes: {unknown:?}");
    // The check can fail.
    assert!(
        !taken.contains("--no-such-option")
            && long_options("a --b-c x--y").into_iter().eq(["--b-c".to_string()])
    );
}

/// The code in `text`: its inline code spans and its indented or fenced code lines.
fn code_of(text: &str) -> Vec<String> {
    let mut code: Vec<String> = text.split('`').skip(1).step_by(2).map(str::to_string).collect();
    let mut fenced = false;
    for line in text.lines() {
        if line.starts_with("```") {
            fenced = !fenced;
        } else if fenced || line.starts_with("    ") {
            code.push(line.to_string());
        }
    }
    code
}

/// The words that follow `ensemble ` in `code` where a subcommand would stand: not an
/// option, a placeholder in capitals (`SUBCOMMAND`), or an ellipsis.
fn subcommands_shown(code: &str) -> Vec<String> {
    let mut out = Vec::new();
    for (i, _) in code.match_indices("ensemble ") {
        if code[..i].ends_with(|c: char| c.is_alphanumeric() || c == '-' || c == '_' || c == '/') {
            continue;
        }
        let word: String =
            code[i + "ensemble ".len()..].chars().take_while(|c| !c.is_whitespace()).collect();
        if word.starts_with(|c: char| c.is_ascii_lowercase()) {
            out.push(word);
        }
    }
    out
}

#[test]
fn every_subcommand_the_docs_show_is_one_ensemble_has() {
    let help = every_help();
    let commands: Vec<&str> = help
        .split("Commands:")
        .nth(1)
        .unwrap()
        .lines()
        .skip(1)
        .take_while(|l| l.starts_with("  "))
        .filter_map(|l| l.split_whitespace().next())
        .collect();
    assert!(
        commands.contains(&"sweep") && commands.contains(&"slurm") && commands.contains(&"help"),
        "{commands:?}"
    );
    let mut unknown = Vec::new();
    let mut shown = 0;
    for (file, text) in docs() {
        for code in code_of(&text) {
            for word in subcommands_shown(&code) {
                shown += 1;
                if !commands.contains(&word.as_str()) {
                    unknown.push(format!("{file}: ensemble {word}"));
                }
            }
        }
    }
    assert!(shown > 20, "only {shown} subcommands found: the pattern no longer matches the docs");
    assert!(unknown.is_empty(), "the docs show subcommands ensemble does not have: {unknown:?}");
    // The check can fail, and reads only code.
    assert_eq!(subcommands_shown("ensemble swep --out d; formation-ensemble run"), ["swep"]);
    assert!(code_of("an ensemble for every cell").is_empty());
}
