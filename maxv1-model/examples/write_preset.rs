//! Writes a built-in preset (`tiny` or `mid`, random weights) into a folder, for the
//! benchmarks in docs/benchmarks.md:
//!
//! ```sh
//! cargo run --release -p maxv1-model --example write_preset -- mid /tmp/mid
//! ```

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let [_, name, dir] = &args[..] else {
        eprintln!("usage: write_preset tiny|mid DIR");
        std::process::exit(2);
    };
    let dir = std::path::Path::new(dir);
    let written = match name.as_str() {
        "tiny" => maxv1_model::presets::write_tiny(dir, 0),
        "mid" => maxv1_model::presets::write_mid(dir, 0),
        other => {
            eprintln!("no preset '{other}' (tiny or mid)");
            std::process::exit(2);
        }
    };
    if let Err(e) = written {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
    println!("wrote the {name} preset to {}", dir.display());
}
