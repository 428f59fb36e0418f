//! The `maxv1` binary: everything lives in the library so the end-to-end tests can call it.

fn main() -> std::process::ExitCode {
    match maxv1_cli::run_from(std::env::args_os()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
