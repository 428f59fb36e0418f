//! Writes a built-in preset (`tiny` or `mid`, random weights) into a folder, for the
//! benchmarks in docs/benchmarks.md, or random weights for a folder's own `config.json` (a
//! preset written first and its config edited: the width experiments of
//! docs/synthetic-world.md):
//!
//! ```sh
//! cargo run --release -p maxv1-model --example write_preset -- mid /tmp/mid
//! cargo run --release -p maxv1-model --example write_preset -- weights /tmp/tiny-wide
//! ```

use std::path::Path;

use maxv1_model::config::QwenVlConfig;
use maxv1_model::error::Result;
use maxv1_model::export::{SaveDtype, random_weights, save_safetensors};

/// `model.safetensors` for `dir/config.json`, drawn from seed 0 as the presets are.
fn weights_for_config(dir: &Path) -> Result<()> {
    let path = dir.join("config.json");
    let text = std::fs::read_to_string(&path)
        .map_err(|e| maxv1_model::error::ModelError::BadConfig { path: path.clone(), reason: e.to_string() })?;
    let cfg = QwenVlConfig::from_json(&text, &path)?;
    save_safetensors(&dir.join("model.safetensors"), &random_weights(&cfg, 0), SaveDtype::F32)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let [_, name, dir] = &args[..] else {
        eprintln!("usage: write_preset tiny|mid|weights DIR");
        std::process::exit(2);
    };
    let dir = Path::new(dir);
    let written = match name.as_str() {
        "tiny" => maxv1_model::presets::write_tiny(dir, 0),
        "mid" => maxv1_model::presets::write_mid(dir, 0),
        "weights" => weights_for_config(dir),
        other => {
            eprintln!("no preset '{other}' (tiny, mid, or weights for DIR/config.json)");
            std::process::exit(2);
        }
    };
    if let Err(e) = written {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
    println!("wrote {name} to {}", dir.display());
}
