//! Where the image stands in the user turn: after the text it is rendered, tokenised and
//! positioned as transformers does (fixture of tools/qwen_image_after_text.py), its tokens then
//! stand a fixed distance from the waypoint tokens whatever the prompt's length, and a
//! checkpoint carries the choice in its `maxv1.json`.

use std::path::{Path, PathBuf};

use maxv1_model::backbone::prompt_ids;
use maxv1_model::chat::{ChatTokenizer, ImagePosition, Message};
use maxv1_model::config::QwenVlConfig;
use maxv1_model::planner::{Answer, Mode, Processor, SETTINGS_FILE, Settings};
use maxv1_model::positions::rope_index;
use maxv1_model::preprocess::{ImageProcessorConfig, preprocess};
use serde_json::Value;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn image() -> image::RgbImage {
    image::open(fixtures().join("tiny/image.png")).unwrap().to_rgb8()
}

fn ints(v: &Value) -> Vec<i64> {
    v.as_array().unwrap().iter().map(|x| x.as_i64().unwrap()).collect()
}

#[test]
fn the_image_after_the_text_is_rendered_and_positioned_as_transformers_does() {
    let want: Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures().join("tiny/image_after_text.json")).unwrap()).unwrap();
    let tok = ChatTokenizer::from_dir(&fixtures().join("tokenizer")).unwrap();
    let cfg = QwenVlConfig::from_file(&fixtures().join("tiny/tied/config.json")).unwrap();
    let pv = preprocess(&image(), &ImageProcessorConfig::default()).unwrap();
    assert_eq!(pv.grid_thw.map(i64::from).to_vec(), ints(&want["image_grid_thw"]));
    let cases = want["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 2);
    for case in cases {
        let prompt = case["prompt"].as_str().unwrap();
        let text = tok.render(&[Message::user_turn(prompt, ImagePosition::AfterText)], true).unwrap();
        assert_eq!(text, case["text"].as_str().unwrap(), "the chat template's text");
        let ids = tok.encode(&ChatTokenizer::expand_image_pads(&text, &[pv.merged_tokens(2)]).unwrap()).unwrap();
        assert_eq!(ids.iter().map(|&i| i64::from(i)).collect::<Vec<_>>(), ints(&case["input_ids"]), "{prompt}");
        let p = rope_index(&ids, cfg.image_token_id, &[pv.grid_thw], 2).unwrap();
        for (axis, want_axis) in case["position_ids"].as_array().unwrap().iter().enumerate() {
            assert_eq!(p.positions[axis], ints(want_axis), "{prompt}: axis {axis}");
        }
        assert_eq!(p.rope_delta, case["rope_delta"].as_i64().unwrap(), "{prompt}");
    }
}

/// For each image token, how far (per M-RoPE axis) the first waypoint token stands after it.
fn offsets_to_the_answer(processor: &Processor, prompt: &str) -> Vec<[i64; 3]> {
    let s = processor.encode(&image(), prompt, Answer::Waypoints).unwrap();
    let first = s.positions[s.prompt_len];
    let image_token = processor.config.image_token_id;
    s.ids
        .iter()
        .zip(&s.positions)
        .filter(|(id, _)| **id == image_token)
        .map(|(_, p)| [0, 1, 2].map(|a| first[a] - p[a]))
        .collect()
}

#[test]
fn after_the_text_every_image_token_stands_as_far_from_the_answer_whatever_the_description() {
    let open =
        |at| Processor::open(&fixtures().join("tiny/tied"), Settings::fresh(Mode::Regression, false, at)).unwrap();
    let short = "You are given a description of the current scene: Night. You want .";
    let long = "You are given a description of the current scene: Intersection, turn left, parked cars, peds on \
                sidewalk, lead vehicle. You want .";
    let after = open(ImagePosition::AfterText);
    let (a, b) = (offsets_to_the_answer(&after, short), offsets_to_the_answer(&after, long));
    assert_eq!(a.len(), 24, "the 8x12 grid merges into 24 image tokens");
    assert_eq!(a, b, "after the text the offsets do not depend on the prompt");
    // Before the text they grow with the prompt's tokens, the same for every image token.
    let before = open(ImagePosition::BeforeText);
    let (c, d) = (offsets_to_the_answer(&before, short), offsets_to_the_answer(&before, long));
    let grown = d[0][0] - c[0][0];
    assert!(grown > 10, "the long description is longer by {grown} tokens");
    assert!(c.iter().zip(&d).all(|(x, y)| (0..3).all(|k| y[k] - x[k] == grown)), "{c:?} {d:?}");
}

#[test]
fn a_checkpoint_carries_its_image_position() {
    let tmp = tempfile::tempdir().unwrap();
    let src = fixtures().join("tiny/tied");
    let after = Processor::open(&src, Settings::fresh(Mode::Regression, false, ImagePosition::AfterText)).unwrap();
    after.save(tmp.path()).unwrap();
    let written: Value =
        serde_json::from_str(&std::fs::read_to_string(tmp.path().join(SETTINGS_FILE)).unwrap()).unwrap();
    assert_eq!(written["image_position"], "after_text");
    // The folder's own setting wins over what a fresh folder would get.
    let back = Processor::from_dir(tmp.path(), Mode::Regression, false).unwrap();
    assert_eq!(back.settings.image_position, ImagePosition::AfterText);
    let s = back.encode(&image(), "You want .", Answer::None).unwrap();
    let after = prompt_ids(&back.tokenizer, &back.config, &s.pixels, "You want .", ImagePosition::AfterText).unwrap();
    assert_eq!(s.ids, after, "the text, then the image");
    // A `maxv1.json` written before the setting existed means the image before the text.
    let mut old = written.clone();
    old.as_object_mut().unwrap().remove("image_position");
    std::fs::write(tmp.path().join(SETTINGS_FILE), old.to_string()).unwrap();
    let back = Processor::from_dir(tmp.path(), Mode::Regression, false).unwrap();
    assert_eq!(back.settings.image_position, ImagePosition::BeforeText);
    let e = "sideways".parse::<ImagePosition>().unwrap_err();
    assert!(e.contains("sideways") && e.contains("before_text | after_text"), "{e}");
}
