use clap::Parser;

fn main() -> std::process::ExitCode {
    cknet::tune_allocator();
    cknet::init_compute_threads();
    let cli = cknet::cli::Cli::parse();
    cknet::cli::init_logging(cli.log_format);
    match cknet::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
