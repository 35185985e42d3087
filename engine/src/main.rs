use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    // The load-time report counts from here.
    fastslow::cli::startup::mark_process_start();
    // Printing into a closed pipe (`fastslow demo | head`) ends the process
    // quietly, as command-line tools do, instead of panicking.
    #[cfg(unix)]
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .without_time()
        .with_target(false)
        .init();
    let cli = fastslow::cli::Cli::parse();
    match fastslow::cli::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(if e.is_user_error() { 2 } else { 1 })
        }
    }
}
