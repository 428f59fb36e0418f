//! The waypoint formulation on the tiny parity checkpoint: teacher forcing equals cached
//! decoding, save/load round trips in the HF layout, RGB-D with a zero depth channel equals
//! RGB, the text baseline's two paths agree.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use maxv1_model::export::{SaveDtype, hf_layout};
use maxv1_model::planner::{Answer, MaxV1, Mode, NUM_WAYPOINTS, Processor};
use maxv1_model::preprocess::{preprocess, preprocess_rgbd, resized_size};
use maxv1_model::weights::Weights;
use serde_json::Value;

fn tied() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny/tied")
}

fn image() -> image::RgbImage {
    image::open(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny/image.png")).unwrap().to_rgb8()
}

const PROMPT: &str = "You want turn left. Output the trajectory.";

fn vec2(t: Tensor<2>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// Largest difference relative to the largest magnitude: different matmul shapes (one row
/// against L rows, K = 1176 against 1568) take different kernels and summation orders, so equal
/// computations agree to f32 rounding, not bit for bit.
fn rel_diff(a: &[f32], b: &[f32]) -> f32 {
    let scale = a.iter().chain(b).fold(1.0f32, |m, v| m.max(v.abs()));
    a.iter().zip(b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}

fn flat(w: &[[f32; 2]; NUM_WAYPOINTS]) -> Vec<f32> {
    w.iter().flatten().copied().collect()
}

fn prev_from(w: &[[f32; 2]; NUM_WAYPOINTS], device: &Device) -> Tensor<2> {
    let mut v = vec![0.0f32, 0.0];
    for p in &w[..NUM_WAYPOINTS - 1] {
        v.extend(p);
    }
    Tensor::from_data(TensorData::new(v, [NUM_WAYPOINTS, 2]), device)
}

#[test]
fn cached_decoding_equals_the_teacher_forced_pass_fed_its_own_predictions() {
    let device = Device::flex();
    let proc = Processor::from_dir(&tied(), Mode::Regression, false).unwrap();
    let model = MaxV1::load(&tied(), &proc, 7, &device).unwrap();
    let s = proc.encode(&image(), PROMPT, Answer::Waypoints).unwrap();
    assert_eq!(s.ids.len(), s.prompt_len + NUM_WAYPOINTS);
    let decoded = model.decode_waypoints(&s).unwrap();
    let forced = vec2(model.forward_waypoints(&s, prev_from(&decoded, &device)).unwrap());
    let worst = rel_diff(&flat(&decoded), &forced);
    assert!(worst <= 1e-5, "teacher forcing vs cached decoding differ by {worst} (relative)");
    // The trajectory is conditioned on the previous waypoints: other inputs, other outputs.
    let zeros = vec2(model.forward_waypoints(&s, Tensor::zeros([NUM_WAYPOINTS, 2], &device)).unwrap());
    assert_eq!(&zeros[..2], &forced[..2], "the first waypoint sees only w_0 = (0, 0)");
    assert!(zeros[2..].iter().zip(&forced[2..]).any(|(a, b)| (a - b).abs() > 1e-4));
    // A fresh head is a pure function of the seed.
    let again = MaxV1::load(&tied(), &proc, 7, &device).unwrap();
    assert_eq!(again.decode_waypoints(&s).unwrap(), decoded);
    let other = MaxV1::load(&tied(), &proc, 8, &device).unwrap();
    assert_ne!(other.decode_waypoints(&s).unwrap(), decoded);
}

#[test]
fn scheduled_samplings_two_passes_share_one_prompt_pass() {
    let device = Device::flex().autodiff();
    let proc = Processor::from_dir(&tied(), Mode::Regression, false).unwrap();
    let model = MaxV1::load(&tied(), &proc, 7, &device).unwrap();
    let s = proc.encode(&image(), PROMPT, Answer::Waypoints).unwrap();
    let prev = |scale: f32, device: &Device| {
        let v: Vec<f32> = (0..2 * NUM_WAYPOINTS).map(|i| i as f32 * scale).collect();
        Tensor::<2>::from_data(TensorData::new(v, [NUM_WAYPOINTS, 2]), device)
    };
    let cache = model.prompt_cache(&s, model.vision_features(&s)).unwrap();
    assert_eq!(cache.len, s.prompt_len);
    // The first pass: the inference copy of the model over the cache without its graph, equal to
    // the same placeholders through the graph (flex's kernels with and without autodiff differ
    // in the last bits).
    let inference = model.valid();
    let first = vec2(inference.waypoints_after(&s, prev(0.3, &inference.device()), &cache.without_autodiff()).unwrap());
    let through_graph = vec2(model.waypoints_after(&s, prev(0.3, &device), &cache).unwrap());
    assert!(rel_diff(&first, &through_graph) <= 1e-5, "{first:?} vs {through_graph:?}");
    // The cache is left as it was: the training pass, fed other waypoints, equals a pass over a
    // prompt of its own.
    let trained = vec2(model.waypoints_after(&s, prev(-0.2, &device), &cache).unwrap());
    let fresh = vec2(model.forward_waypoints(&s, prev(-0.2, &device)).unwrap());
    assert_eq!(trained, fresh);
    assert!(rel_diff(&trained, &through_graph) > 1e-4, "the fed waypoints must matter");
    // A cache of another prompt's length is refused.
    let short = proc.encode(&image(), "Go.", Answer::Waypoints).unwrap();
    let other = model.prompt_cache(&short, model.vision_features(&short)).unwrap();
    let e = model.waypoints_after(&s, prev(0.3, &device), &other).unwrap_err().to_string();
    assert!(e.contains(&format!("{}", other.len)) && e.contains(&format!("{}", s.prompt_len)), "{e}");
}

#[test]
fn save_writes_the_hf_layout_and_loads_back_identically() {
    let device = Device::flex();
    let proc = Processor::from_dir(&tied(), Mode::Regression, false).unwrap();
    let model = MaxV1::load(&tied(), &proc, 3, &device).unwrap();
    let s = proc.encode(&image(), PROMPT, Answer::None).unwrap();
    let before = model.decode_waypoints(&s).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("ckpt");
    model.save(&proc, &out, SaveDtype::F32).unwrap();

    // Same keys and shapes as the checkpoint we loaded, and as the layout the config describes;
    // bf16 weights upcast to f32 are written back unchanged.
    let saved = Weights::open(&out).unwrap();
    let layout = hf_layout(&proc.config);
    for (key, shape) in &layout {
        assert_eq!(saved.shape(key), Some(shape.as_slice()), "{key}");
    }
    drop(saved);
    let raw_a = std::fs::read(tied().join("model.safetensors")).unwrap();
    let raw_b = std::fs::read(out.join("model.safetensors")).unwrap();
    let (a, b) = (
        safetensors::SafeTensors::deserialize(&raw_a).unwrap(),
        safetensors::SafeTensors::deserialize(&raw_b).unwrap(),
    );
    assert_eq!((a.len(), b.len()), (layout.len(), layout.len()));
    for (key, va) in a.tensors() {
        let vb = b.tensor(&key).unwrap();
        assert_eq!(va.shape(), vb.shape(), "{key}");
        let fa: Vec<f32> = va
            .data()
            .chunks_exact(2)
            .map(|c| f32::from_bits((u16::from_le_bytes([c[0], c[1]]) as u32) << 16))
            .collect();
        let fb: Vec<f32> = vb.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        assert_eq!(fa, fb, "{key}");
    }

    // The folder is a Max-V1 checkpoint: settings, tokenizer with the waypoint token, head.
    let proc2 = Processor::from_dir(&out, Mode::Text, true).unwrap();
    assert_eq!(proc2.settings.mode, Mode::Regression, "maxv1.json wins over the defaults");
    assert_eq!(proc2.waypoint_id, proc.waypoint_id);
    let reloaded = MaxV1::load(&out, &proc2, 999, &device).unwrap();
    assert_eq!(reloaded.decode_waypoints(&s).unwrap(), before);

    // bf16: half the bytes, still loads, close to the f32 model.
    let out16 = tmp.path().join("bf16");
    model.save(&proc, &out16, SaveDtype::Bf16).unwrap();
    let size = |p: &Path| std::fs::metadata(p.join("model.safetensors")).unwrap().len();
    assert!((size(&out16) as f64) < 0.6 * size(&out) as f64, "{} vs {}", size(&out16), size(&out));
    let m16 = MaxV1::load(&out16, &Processor::from_dir(&out16, Mode::Regression, false).unwrap(), 0, &device).unwrap();
    let w16 = m16.decode_waypoints(&s).unwrap();
    assert!(w16.iter().flatten().zip(before.iter().flatten()).all(|(a, b)| (a - b).abs() < 1e-2));
}

#[test]
fn rgbd_with_a_zero_depth_channel_equals_rgb() {
    let device = Device::flex();
    let rgb = Processor::from_dir(&tied(), Mode::Regression, false).unwrap();
    let rgbd = Processor::from_dir(&tied(), Mode::Regression, true).unwrap();
    assert_eq!(rgbd.config.vision.in_channels, 4);
    let m3 = MaxV1::load(&tied(), &rgb, 5, &device).unwrap();
    let m4 = MaxV1::load(&tied(), &rgbd, 5, &device).unwrap();
    assert_eq!(m4.vlm.model.visual.in_channels(), 4);
    let img = image();
    let (w, h) = resized_size(img.width(), img.height(), &rgb.image_processor).unwrap();
    let p3 = preprocess(&img, &rgb.image_processor).unwrap();
    let zero = preprocess_rgbd(&img, &vec![0.0; (w * h) as usize], &rgb.image_processor).unwrap();
    assert_eq!(zero.row_len, 4 * 2 * 14 * 14);
    // The colour part of every row is the RGB row.
    for (a, b) in zero.data.chunks(zero.row_len).zip(p3.data.chunks(p3.row_len)) {
        assert_eq!(&a[..p3.row_len], b);
    }
    let a = m3.decode_waypoints(&rgb.encode_pixels(p3, PROMPT, Answer::None).unwrap()).unwrap();
    let b = m4.decode_waypoints(&rgbd.encode_pixels(zero, PROMPT, Answer::None).unwrap()).unwrap();
    let d = rel_diff(&flat(&a), &flat(&b));
    assert!(d <= 1e-5, "zero depth contributes nothing: relative difference {d}");
    // Real depth changes the output (the depth weights are not zero).
    let depth: Vec<f32> = (0..w * h).map(|i| 5.0 + (i % 97) as f32).collect();
    let d = preprocess_rgbd(&img, &depth, &rgb.image_processor).unwrap();
    let c = m4.decode_waypoints(&rgbd.encode_pixels(d, PROMPT, Answer::None).unwrap()).unwrap();
    assert!(rel_diff(&flat(&a), &flat(&c)) > 1e-3);
    // A depth map of the wrong size is named.
    let e = preprocess_rgbd(&img, &[0.0; 7], &rgb.image_processor).unwrap_err().to_string();
    assert!(e.contains("7 values") && e.contains(&format!("{w}x{h}")), "{e}");
    // The 4-channel model saves with in_channels 4 and loads back as RGB-D.
    let tmp = tempfile::tempdir().unwrap();
    m4.save(&rgbd, tmp.path(), SaveDtype::F32).unwrap();
    let back = Processor::from_dir(tmp.path(), Mode::Regression, false).unwrap();
    assert!(back.settings.fusion);
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tmp.path().join("config.json")).unwrap()).unwrap();
    assert_eq!(cfg["vision_config"]["in_channels"], 4);
    let m4b = MaxV1::load(tmp.path(), &back, 0, &device).unwrap();
    let d = preprocess_rgbd(&img, &depth, &rgb.image_processor).unwrap();
    assert_eq!(m4b.decode_waypoints(&back.encode_pixels(d, PROMPT, Answer::None).unwrap()).unwrap(), c);
}

#[test]
fn text_answer_logits_agree_with_greedy_generation() {
    let device = Device::flex();
    let proc = Processor::from_dir(&tied(), Mode::Text, false).unwrap();
    let model = MaxV1::load(&tied(), &proc, 0, &device).unwrap();
    let s = proc.encode(&image(), PROMPT, Answer::None).unwrap();
    let generated = model.generate_text(&s, 12, &[]).unwrap();
    assert_eq!(generated.len(), 12);
    // Feeding the generated tokens as the answer: each row's argmax is the next generated token.
    let text = proc.tokenizer.tokenizer.decode(&generated, false).unwrap();
    let mut t = s.clone();
    t.ids.extend(&generated);
    t.positions.extend((0..generated.len()).map(|k| [(s.prompt_len + k) as i64 + s.rope_delta; 3]));
    let logits = model.answer_logits(&t).unwrap();
    let [rows, v] = logits.dims();
    assert_eq!(rows, generated.len());
    let l = vec2(logits);
    for (r, &tok) in generated.iter().enumerate() {
        let row = &l[r * v..(r + 1) * v];
        let best = row.iter().enumerate().fold((0, f32::MIN), |b, (i, &x)| if x > b.1 { (i, x) } else { b }).0;
        assert_eq!(best as u32, tok, "row {r}");
    }
    // The training sample of a text answer ends with <|im_end|> and only the answer is scored.
    let train = proc.encode(&image(), PROMPT, Answer::Text(&text)).unwrap();
    assert_eq!(*train.ids.last().unwrap(), proc.im_end_id);
    assert_eq!(train.prompt_len, s.prompt_len);
}

#[test]
fn the_tiny_preset_is_a_loadable_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    maxv1_model::presets::write_tiny(tmp.path(), 1).unwrap();
    let proc = Processor::from_dir(tmp.path(), Mode::Regression, false).unwrap();
    let model = MaxV1::load(tmp.path(), &proc, 0, &Device::flex()).unwrap();
    let img = image::RgbImage::from_fn(256, 144, |x, y| image::Rgb([(x % 256) as u8, (y * 2) as u8, 90]));
    let s = proc.encode(&img, PROMPT, Answer::None).unwrap();
    assert_eq!(s.pixels.grid_thw, [1, 8, 14], "256x144 -> 196x112 under the tiny image budget");
    let w = model.decode_waypoints(&s).unwrap();
    assert!(w.iter().flatten().all(|v| v.is_finite()));
    // Same seed, same bytes.
    let tmp2 = tempfile::tempdir().unwrap();
    maxv1_model::presets::write_tiny(tmp2.path(), 1).unwrap();
    let read = |p: &Path| std::fs::read(p.join("model.safetensors")).unwrap();
    assert_eq!(read(tmp.path()), read(tmp2.path()));
}

#[test]
fn checkpoints_carry_the_source_configs() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    std::fs::create_dir(&src).unwrap();
    for f in ["config.json", "model.safetensors", "tokenizer.json", "tokenizer_config.json", "generation_config.json"] {
        std::fs::copy(tied().join(f), src.join(f)).unwrap();
    }
    // A hub-style preprocessor config: a class name, `size` as transformers 5 writes it.
    let pp = serde_json::json!({"image_processor_type": "Qwen2VLImageProcessor", "processor_class": "Qwen2_5_VLProcessor",
        "size": {"shortest_edge": 3136, "longest_edge": 12845056}, "patch_size": 14, "merge_size": 2,
        "temporal_patch_size": 2, "do_resize": true});
    std::fs::write(src.join("preprocessor_config.json"), pp.to_string()).unwrap();
    let mut tc: Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("tokenizer_config.json")).unwrap()).unwrap();
    tc["added_tokens_decoder"] = serde_json::json!({"402": {"content": "<|im_end|>", "special": true}});
    std::fs::write(src.join("tokenizer_config.json"), tc.to_string()).unwrap();

    let mut proc = Processor::from_dir(&src, Mode::Regression, false).unwrap();
    proc.image_processor.max_pixels = 200_704; // as `--max-pixels 200704`
    let model = MaxV1::load(&src, &proc, 3, &Device::flex()).unwrap();
    let out = tmp.path().join("ckpt");
    model.save(&proc, &out, SaveDtype::F32).unwrap();
    let json = |p: PathBuf| -> Value { serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap() };

    assert_eq!(json(out.join("generation_config.json")), json(tied().join("generation_config.json")));
    let saved_tc = json(out.join("tokenizer_config.json"));
    assert_eq!(saved_tc["chat_template"], tc["chat_template"]);
    assert_eq!(saved_tc["added_tokens_decoder"]["402"], tc["added_tokens_decoder"]["402"]);
    let wp = &saved_tc["added_tokens_decoder"][proc.waypoint_id.to_string()];
    assert_eq!((wp["content"].as_str(), wp["special"].as_bool()), (Some("<|waypoint|>"), Some(true)));
    let saved_pp = json(out.join("preprocessor_config.json"));
    assert_eq!(saved_pp["image_processor_type"], "Qwen2VLImageProcessor");
    assert_eq!(saved_pp["do_resize"], true);
    assert_eq!(
        (saved_pp["max_pixels"].as_u64(), saved_pp["size"]["longest_edge"].as_u64()),
        (Some(200_704), Some(200_704))
    );

    // Loaded and saved again, nothing changes: the checkpoint is a fixed point.
    let again = Processor::from_dir(&out, Mode::Regression, false).unwrap();
    assert_eq!(again.image_processor.max_pixels, 200_704);
    let out2 = tmp.path().join("ckpt2");
    MaxV1::load(&out, &again, 3, &Device::flex()).unwrap().save(&again, &out2, SaveDtype::F32).unwrap();
    for f in ["tokenizer_config.json", "generation_config.json", "preprocessor_config.json", "config.json"] {
        assert_eq!(json(out.join(f)), json(out2.join(f)), "{f}");
    }
}
