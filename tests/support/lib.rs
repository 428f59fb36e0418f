//! Helpers shared by the end-to-end tests in `tests/`.

/// Runs the `maxv1` command line in-process with these arguments (without the program name).
pub fn maxv1(args: &[&str]) -> anyhow::Result<()> {
    let mut full = vec!["maxv1"];
    full.extend_from_slice(args);
    maxv1_cli::run_from(full)
}
