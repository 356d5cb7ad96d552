//! `ensemble`: the command line. Errors in the input exit with status 2 and a message
//! naming the option; anything else that fails exits with status 1.
//!
//! [`args`] holds the arguments, [`commands`] one thin function per subcommand; the work
//! is the library's.

/// `eprintln!` that a failing stderr (a full disk under `2> FILE`, as a Slurm job's
/// error file can be) does not turn into a panic: notices and progress are not the
/// results, so the command goes on and writes its files.
macro_rules! errln {
    ($($t:tt)*) => {{
        use std::io::Write;
        let _ = writeln!(std::io::stderr(), $($t)*);
    }};
}

mod args;
mod commands;

use args::{Cli, Command};
use clap::Parser;
use formation_ensemble::Error;

fn main() {
    #[cfg(feature = "gpu")]
    formation_ensemble::gpu::context::quiet_device_select_without_session();
    let cli = Cli::parse_from(args::with_negative_values_joined(std::env::args_os()));
    // The worker threads first: anything parallel would start rayon's default pool.
    let threads = cli.engine().map_or(Ok(()), args::EngineArgs::install_threads);
    let result = threads.and_then(|()| match cli.command {
        Some(Command::Run(a)) => commands::run(&a),
        None => commands::run(&cli.run),
        Some(Command::Verify(v)) => commands::verify(&v),
        Some(Command::Adapters) => commands::adapters(),
        Some(Command::Plot(p)) => commands::plot(&p),
        Some(Command::Figure(f)) => commands::figure(&f),
        Some(Command::Sweep(w)) => commands::sweep(&w),
        Some(Command::Merge(m)) => commands::merge(&m),
        Some(Command::Slurm(a)) => commands::slurm(&a),
    });
    // Results that did not reach stdout (a full disk under `> FILE`) fail the command,
    // which has still written its files.
    let lost = commands::stdout_lost();
    if let Err(e) = result {
        let bad_input =
            e.chain().any(|c| c.downcast_ref::<Error>().is_some_and(Error::is_bad_input));
        errln!("error: {e:#}");
        std::process::exit(if bad_input { 2 } else { 1 });
    }
    if lost {
        errln!("error: the results printed to stdout are incomplete (see above)");
        std::process::exit(1);
    }
}
