//! Prompts against transformers (`tools/qwen_tokenizer.py`): the rendered chat template, the
//! expanded image pads and the token ids, on a tiny Qwen2-style tokenizer.

use std::path::{Path, PathBuf};

use maxv1_model::chat::{ChatTokenizer, Content, Message, Part, QWEN2_5_VL_TEMPLATE};
use serde_json::Value;

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tokenizer")
}

fn messages(v: &Value) -> Vec<Message> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|m| Message {
            role: m["role"].as_str().unwrap().into(),
            content: match &m["content"] {
                Value::String(s) => Content::Text(s.clone()),
                parts => Content::Parts(
                    parts
                        .as_array()
                        .unwrap()
                        .iter()
                        .map(|p| match p["type"].as_str().unwrap() {
                            "image" => Part::Image,
                            _ => Part::Text { text: p["text"].as_str().unwrap().into() },
                        })
                        .collect(),
                ),
            },
        })
        .collect()
}

#[test]
fn template_expansion_and_ids_match_transformers() {
    let reference: Value = serde_json::from_str(&std::fs::read_to_string(dir().join("cases.json")).unwrap()).unwrap();
    let mut tok = ChatTokenizer::from_dir(&dir()).unwrap();
    for case in reference["cases"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let text = tok.render(&messages(&case["messages"]), true).unwrap();
        assert_eq!(text, case["text"].as_str().unwrap(), "{name}: rendered text");
        let merged: Vec<usize> = case["grids"]
            .as_array()
            .unwrap()
            .iter()
            .map(|g| (0..3).map(|i| g[i].as_u64().unwrap() as usize).product::<usize>() / 4)
            .collect();
        let ids = tok.encode(&ChatTokenizer::expand_image_pads(&text, &merged).unwrap()).unwrap();
        let want: Vec<u32> = case["ids"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u32).collect();
        assert_eq!(ids, want, "{name}: ids");
    }
    // The embedded fallback template is the same one.
    assert_eq!(tok.template, QWEN2_5_VL_TEMPLATE);
    // The waypoint placeholder gets len(tokenizer), and ten of them encode as ten ids.
    let id = tok.add_waypoint_token();
    assert_eq!(id as u64, reference["waypoint_id"].as_u64().unwrap());
    assert_eq!(tok.add_waypoint_token(), id, "adding twice keeps one token");
    let a = &reference["assistant_waypoints"];
    let ids = tok.encode(a["text"].as_str().unwrap()).unwrap();
    let want: Vec<u32> = a["ids"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u32).collect();
    assert_eq!(ids, want);
    assert_eq!(ids.iter().filter(|&&i| i == id).count(), 10);
}

#[test]
fn image_pad_count_must_match() {
    let text = "<|vision_start|><|image_pad|><|vision_end|>hi";
    assert_eq!(ChatTokenizer::expand_image_pads(text, &[3]).unwrap().matches("<|image_pad|>").count(), 3);
    let e = ChatTokenizer::expand_image_pads(text, &[3, 4]).unwrap_err().to_string();
    assert!(e.contains("1 image placeholders but 2 images"), "{e}");
}

#[test]
fn missing_tokenizer_is_named() {
    let e = ChatTokenizer::from_dir(Path::new("/nonexistent/ckpt")).unwrap_err().to_string();
    assert!(e.contains("/nonexistent/ckpt/tokenizer.json"), "{e}");
}
