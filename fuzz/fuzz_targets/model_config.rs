//! `config.json` and `preprocessor_config.json` from any bytes: an error or a configuration,
//! never a panic, and an accepted pair never panics in the sizes derived from it.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use maxv1_model::config::QwenVlConfig;
use maxv1_model::preprocess::{ImageProcessorConfig, resized_size};

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    // One input feeds both parsers.
    if let Ok(cfg) = QwenVlConfig::from_json(text, Path::new("config.json")) {
        let _ = cfg.parameter_count();
        let _ = cfg.text.head_dim();
    }
    if let Ok(pp) = ImageProcessorConfig::from_json(text, Path::new("preprocessor_config.json")) {
        for (w, h) in [(1, 1), (13, 13), (1600, 900), (3840, 2160), (u32::MAX, 1), (20_000, 100)] {
            let _ = resized_size(w, h, &pp);
        }
    }
});
