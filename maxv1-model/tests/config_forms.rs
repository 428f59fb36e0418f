//! config.json in the hub's flat form and in the nested form transformers 5.x writes for the
//! same model (`tools/qwen_configs.py`) resolve to the same architecture.

use std::path::Path;

use maxv1_model::config::QwenVlConfig;

#[test]
fn flat_and_nested_forms_agree() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/config");
    let flat = QwenVlConfig::from_file(&dir.join("qwen2_5_vl_3b_hub.json")).unwrap();
    let nested = QwenVlConfig::from_file(&dir.join("qwen2_5_vl_3b_transformers5.json")).unwrap();
    assert_eq!(flat, nested);
    let t = &flat.text;
    assert_eq!((t.hidden_size, t.num_hidden_layers, t.num_attention_heads, t.num_key_value_heads), (2048, 36, 16, 2));
    assert_eq!((t.intermediate_size, t.vocab_size, t.mrope_section), (11008, 151936, [16, 24, 24]));
    assert_eq!((t.rope_theta, t.rms_norm_eps, t.tie_word_embeddings), (1e6, 1e-6, true));
    let v = &flat.vision;
    assert_eq!((v.depth, v.hidden_size, v.num_heads, v.intermediate_size), (32, 1280, 16, 3420));
    assert_eq!(
        (v.window_size, v.fullatt_block_indexes.clone(), v.out_hidden_size, v.in_channels),
        (112, vec![7, 15, 23, 31], 2048, 3)
    );
    assert_eq!((flat.image_token_id, flat.vision_start_token_id), (151655, 151652));
    // The spec counts 3.755 B unique parameters for the 3B model (tied head).
    let n = flat.parameter_count();
    assert!((n as f64 / 1e9 - 3.755).abs() < 0.001, "{n}");
}

#[test]
fn seven_b_parameter_count_matches_the_spec() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/config");
    let text = std::fs::read_to_string(dir.join("qwen2_5_vl_3b_hub.json")).unwrap();
    // Qwen2.5-VL-7B: 3584 wide, 28 layers, 28 heads, 4 KV heads, MLP 18944, 152064 rows, untied.
    let seven = text
        .replace("\"hidden_size\": 2048", "\"hidden_size\": 3584")
        .replace("\"out_hidden_size\": 2048", "\"out_hidden_size\": 3584")
        .replace("\"intermediate_size\": 11008", "\"intermediate_size\": 18944")
        .replace("\"num_attention_heads\": 16", "\"num_attention_heads\": 28")
        .replace("\"num_hidden_layers\": 36", "\"num_hidden_layers\": 28")
        .replace("\"num_key_value_heads\": 2", "\"num_key_value_heads\": 4")
        .replace("\"tie_word_embeddings\": true", "\"tie_word_embeddings\": false")
        .replace("\"vocab_size\": 151936", "\"vocab_size\": 152064");
    let c = QwenVlConfig::from_json(&seven, Path::new("7b.json")).unwrap();
    assert_eq!(c.text.head_dim(), 128);
    let n = c.parameter_count();
    assert!((n as f64 / 1e9 - 8.292).abs() < 0.001, "{n}");
}
