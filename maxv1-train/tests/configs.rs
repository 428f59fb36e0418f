//! The configurations shipped in `configs/`: each parses, validates, says what the paper says,
//! and comments every key (a block of keys shares the comment above it).

use std::path::{Path, PathBuf};

use maxv1_model::device::Precision;
use maxv1_model::planner::Mode;
use maxv1_train::config::TrainConfig;
use maxv1_train::gradients::MultiDeviceOptim;

fn configs() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs")
}

fn load(name: &str) -> TrainConfig {
    let c = TrainConfig::from_file(&configs().join(name)).unwrap();
    c.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
    c
}

#[test]
fn every_shipped_file_parses_validates_and_comments_its_keys() {
    let mut names: Vec<String> = std::fs::read_dir(configs())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.ends_with(".toml"))
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "8-gpu.toml",
            "demo.toml",
            "lora-3b.toml",
            "paper-mimo-vl-7b.toml",
            "paper-qwen2.5-vl-3b.toml",
            "paper-qwen2.5-vl-7b.toml"
        ]
    );
    for name in &names {
        load(name);
        let text = std::fs::read_to_string(configs().join(name)).unwrap();
        // A key line must follow a comment, a table header or another key line of the same
        // commented block.
        let mut commented = false;
        for (i, line) in text.lines().enumerate() {
            let l = line.trim();
            if l.starts_with('#') || l.starts_with('[') {
                commented = true;
            } else if l.is_empty() {
                commented = false;
            } else {
                assert!(commented, "{name}:{}: '{l}' has no comment above it", i + 1);
            }
        }
    }
}

#[test]
fn the_paper_configurations_say_what_the_paper_says() {
    for (name, model) in [
        ("paper-qwen2.5-vl-3b.toml", "Qwen2.5-VL-3B-Instruct"),
        ("paper-qwen2.5-vl-7b.toml", "Qwen2.5-VL-7B-Instruct"),
        ("paper-mimo-vl-7b.toml", "MiMo-VL-7B-RL"),
        ("8-gpu.toml", "Qwen2.5-VL-3B-Instruct"),
    ] {
        let c = load(name);
        // The checkpoint folder, named for the model.
        assert!(
            matches!(&c.model, Some(maxv1_model::hub::ModelSource::Dir(d)) if d.ends_with(model)),
            "{name}: {:?}",
            c.model
        );
        assert_eq!((c.mode, c.lr, c.epochs), (Mode::Regression, 1e-5, 8), "{name}");
        let ss = c.scheduled_sampling;
        assert_eq!((ss.enabled, ss.start, ss.per_epoch, ss.cap), (true, 0.4, 0.1, 0.6), "{name}");
        assert!(c.balanced_sampling && !c.freeze_vision && c.lora.is_none(), "{name}");
        assert_eq!(c.samples_per_step(), 8, "{name}");
        // Native frames: 1600x900 resizes to 1596x896 within this budget.
        assert!(c.max_pixels.is_some_and(|p| (1596 * 896..1624 * 924).contains(&p)), "{name}: {:?}", c.max_pixels);
        assert_eq!(c.precision, Precision::Bf16, "{name}");
    }
    let gpus = load("8-gpu.toml");
    assert_eq!(
        (gpus.devices, gpus.grad_accum, gpus.multi_device_optim),
        ((0..8).collect(), 1, MultiDeviceOptim::Sharded)
    );
    let lora = load("lora-3b.toml");
    let l = lora.lora.expect("a [lora] table");
    assert_eq!((l.rank, l.alpha, l.vision, l.targets.len()), (16, 32.0, false, 7));
}
