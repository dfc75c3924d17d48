//! The `cknet` command: the command line (`cli/`) and the timing harness behind `cknet bench`
//! (`bench/`) on top of the library.

mod bench;
mod cli;

use clap::Parser;

fn main() -> std::process::ExitCode {
    cknet::tune_allocator();
    cknet::init_compute_threads();
    let cli = cli::Cli::parse();
    cli::init_logging(cli.log_format);
    match cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
