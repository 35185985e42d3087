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
    let filter = || {
        tracing_subscriber::EnvFilter::try_from_default_env()
            .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"))
    };
    if std::env::var_os("FASTSLOW_SPANS").is_some() {
        // With RUST_LOG=fastslow=debug: one line per stage span (tick,
        // schedule, expert, append, rebuild, recompute, heads) as it closes,
        // with its busy and idle time.
        tracing_subscriber::fmt()
            .with_writer(std::io::stderr)
            .with_env_filter(filter())
            .with_target(false)
            .with_span_events(tracing_subscriber::fmt::format::FmtSpan::CLOSE)
            .init();
    } else {
        tracing_subscriber::fmt()
            .with_writer(std::io::stderr)
            .with_env_filter(filter())
            .without_time()
            .with_target(false)
            .init();
    }
    let cli = fastslow::cli::Cli::parse();
    match fastslow::cli::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(if e.is_user_error() { 2 } else { 1 })
        }
    }
}
