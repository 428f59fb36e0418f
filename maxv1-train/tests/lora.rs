//! LoRA fine-tuning: only the adapter factors and the head train, the base stays bit-identical,
//! and a LoRA run resumes exactly (factor ids and initialisation are ours, not Burn's random
//! ones).

mod common;

use std::path::Path;
use std::sync::atomic::AtomicBool;

use maxv1_model::config::QwenVlConfig;
use maxv1_model::weights::Weights;
use maxv1_train::checkpoint::resolve;
use maxv1_train::config::TrainConfig;
use maxv1_train::lora::{ADAPTER_FILE, LoraConfig};
use maxv1_train::trainer::{Observer, Quiet, RunInfo, run_config, train};

struct Info(Option<(usize, usize)>);
impl Observer for Info {
    fn start(&mut self, i: &RunInfo) {
        self.0 = Some((i.parameters, i.trainable_parameters));
    }
}

fn tensor(dir: &Path, key: &str) -> Vec<f32> {
    Weights::open(dir).unwrap().take_values(key).unwrap().1
}

#[test]
fn lora_trains_only_factors_and_head_and_resumes_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, index, _) = common::world(tmp.path(), 2, 12, 5);
    let lora = LoraConfig { rank: 4, alpha: 8.0, targets: vec!["q_proj".into(), "down_proj".into()], vision: false };
    let base = TrainConfig {
        max_steps: Some(8),
        epochs: 10,
        lr: 3e-3,
        lora: Some(lora.clone()),
        ..common::tiny_run(&root, &index, &tmp.path().join("a"))
    };
    let no = AtomicBool::new(false);
    let mut info = Info(None);
    train(&base, false, &mut info, &no).unwrap();

    // Trained: rank x (in + out) per adapted matrix, plus the head; nothing else.
    let init = base.out.join("tiny-init");
    let cfg = QwenVlConfig::from_file(&init.join("config.json")).unwrap();
    let (d, i, layers) = (cfg.text.hidden_size, cfg.text.intermediate_size, cfg.text.num_hidden_layers);
    let factors = layers * lora.rank * ((d + d) + (i + d));
    let head = (2 * d + d) + 2 * (d * d + d) + (d * 2 + 2);
    let (total, trained) = info.0.unwrap();
    assert_eq!(trained, factors + head, "of {total} parameters");

    // The merged checkpoint: adapted matrices moved, every other backbone tensor is the base's.
    let last = resolve(&base.out).unwrap();
    let w = Weights::open(&last).unwrap();
    let keys: Vec<String> = w.unused("");
    drop(w);
    let mut moved = 0;
    for key in &keys {
        let same = tensor(&init, key) == tensor(&last, key);
        let adapted = key.starts_with("model.layers.")
            && (key.ends_with("self_attn.q_proj.weight") || key.ends_with("mlp.down_proj.weight"));
        if adapted {
            moved += !same as usize;
        } else {
            assert!(same, "{key} changed under LoRA");
        }
    }
    assert_eq!(moved, 2 * layers, "every adapted matrix moved");
    assert!(last.join(ADAPTER_FILE).is_file());

    // 4 steps + resume + 4 = 8 steps: same losses, same factors, same merged weights.
    let b = TrainConfig { max_steps: Some(4), out: tmp.path().join("b"), ..base.clone() };
    train(&b, false, &mut Quiet, &no).unwrap();
    let resumed = TrainConfig { max_steps: Some(8), ..run_config(&b.out).unwrap() };
    assert_eq!(resumed.lora, Some(lora));
    train(&resumed, true, &mut Quiet, &no).unwrap();
    let losses = |run: &Path| -> Vec<String> {
        std::fs::read_to_string(run.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["loss"].to_string())
            .collect()
    };
    assert_eq!(losses(&base.out), losses(&b.out));
    let file = |run: &Path, f: &str| std::fs::read(resolve(run).unwrap().join(f)).unwrap();
    for f in [ADAPTER_FILE, "model.safetensors", "waypoint_head.safetensors"] {
        assert!(file(&base.out, f) == file(&b.out, f), "{f} differs after resume");
    }
}

#[test]
fn lora_settings_are_checked() {
    let bad = |l: LoraConfig, fusion: bool| {
        TrainConfig { lora: Some(l), fusion, ..Default::default() }.validate().unwrap_err().to_string()
    };
    assert!(bad(LoraConfig { rank: 0, ..Default::default() }, false).contains("rank"));
    assert!(bad(LoraConfig { targets: vec!["qkv_proj".into()], ..Default::default() }, false).contains("'qkv_proj'"));
    assert!(bad(LoraConfig::default(), true).contains("fusion"));
}
