//! Everything before the network itself against transformers on the tiny random-weight
//! checkpoints of `tools/qwen_tiny_reference.py`: both config forms, the parameter count of the
//! saved tensors, the prompt ids, the vision window layout, and the 3-D M-RoPE positions.

use std::path::{Path, PathBuf};

use maxv1_model::chat::{ChatTokenizer, Message};
use maxv1_model::config::QwenVlConfig;
use maxv1_model::device::Backend;
use maxv1_model::positions::{rope_index, window_layout};
use maxv1_model::preprocess::{ImageProcessorConfig, preprocess};
use safetensors::SafeTensors;

/// The committed fixtures: under the crate folder of the run (`cargo test` sets
/// `CARGO_MANIFEST_DIR`, as tools/gpu-check.sh does for the bundled test binary), else of the
/// build.
fn fixtures() -> PathBuf {
    let dir =
        std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from);
    dir.join("tests/fixtures")
}

fn ints(st: &SafeTensors, name: &str) -> Vec<i64> {
    let t = st.tensor(name).unwrap();
    assert_eq!(t.dtype(), safetensors::Dtype::I64, "{name}");
    bytemuck::pod_collect_to_vec(t.data())
}

/// Sum of the element counts of every tensor in the checkpoint's safetensors files.
fn saved_parameters(dir: &Path) -> u64 {
    let mut n = 0u64;
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        if name.starts_with("model") && name.ends_with(".safetensors") {
            let bytes = std::fs::read(&p).unwrap();
            let st = SafeTensors::deserialize(&bytes).unwrap();
            n += st.tensors().iter().map(|(_, t)| t.shape().iter().product::<usize>() as u64).sum::<u64>();
        }
    }
    n
}

#[test]
fn inputs_and_positions_match_transformers() {
    let image = image::open(fixtures().join("tiny/image.png")).unwrap().to_rgb8();
    let pv = preprocess(&image, &ImageProcessorConfig::default()).unwrap();
    let tok = ChatTokenizer::from_dir(&fixtures().join("tokenizer")).unwrap();
    for (name, tied) in [("tied", true), ("untied", false)] {
        let dir = fixtures().join("tiny").join(name);
        let cfg = QwenVlConfig::from_file(&dir.join("config.json")).unwrap();
        assert_eq!(cfg.text.tie_word_embeddings, tied, "{name}");
        assert_eq!((cfg.text.hidden_size, cfg.text.num_key_value_heads, cfg.text.mrope_section), (128, 2, [4, 6, 6]));
        assert_eq!((cfg.vision.depth, cfg.vision.fullatt_block_indexes.clone()), (4, vec![1, 3]));
        assert_eq!(cfg.parameter_count(), saved_parameters(&dir), "{name}: parameter count vs the saved tensors");

        let bytes = std::fs::read(dir.join("reference.safetensors")).unwrap();
        let r = SafeTensors::deserialize(&bytes).unwrap();
        let grid = ints(&r, "image_grid_thw");
        assert_eq!(grid, pv.grid_thw.iter().map(|&v| v as i64).collect::<Vec<_>>());

        // The prompt: chat template, image-pad expansion, ids.
        let text = tok.render(&[Message::user_with_image("You want follow the road. Every 0.5s")], true).unwrap();
        let expanded = ChatTokenizer::expand_image_pads(&text, &[pv.merged_tokens(2)]).unwrap();
        let ids = tok.encode(&expanded).unwrap();
        let want: Vec<u32> = ints(&r, "input_ids").iter().map(|&v| v as u32).collect();
        assert_eq!(ids, want, "{name}: input ids");
        let mm: Vec<i64> = ids.iter().map(|&i| (i == cfg.image_token_id) as i64).collect();
        assert_eq!(mm, ints(&r, "mm_token_type_ids"));

        // Vision window layout.
        let grids = [pv.grid_thw];
        let l = window_layout(&grids, 2, 14, cfg.vision.window_size as u32);
        assert_eq!(l.window_index.iter().map(|&v| v as i64).collect::<Vec<_>>(), ints(&r, "window_index"));
        assert_eq!(l.cu_window_seqlens.iter().map(|&v| v as i64).collect::<Vec<_>>(), ints(&r, "cu_window_seqlens"));
        assert!(l.cu_window_seqlens.len() > 2, "the fixture has several windows");
        // Ragged: the right or bottom edge windows are smaller, so the per-window attention that
        // the parity below checks batches windows of more than one length.
        let lens: std::collections::BTreeSet<usize> = l.cu_window_seqlens.windows(2).map(|w| w[1] - w[0]).collect();
        assert!(lens.len() > 1, "{name}: window lengths {lens:?}");

        // 3-D positions and the rope delta.
        let p = rope_index(&ids, cfg.image_token_id, &grids, 2).unwrap();
        let want = ints(&r, "position_ids"); // [3, 1, L]
        let l_len = ids.len();
        for axis in 0..3 {
            assert_eq!(&p.positions[axis][..], &want[axis * l_len..(axis + 1) * l_len], "{name}: axis {axis}");
        }
        assert_eq!(vec![p.rope_delta], ints(&r, "rope_deltas"));
    }
}

fn floats(st: &SafeTensors, name: &str) -> Vec<f32> {
    bytemuck::pod_collect_to_vec(st.tensor(name).unwrap().data())
}

fn max_diff(a: &[f32], b: &[f32]) -> (f32, f32) {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
    (a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max), scale)
}

/// The parity check on every backend under test (flex, ndarray; wgpu and cuda where their driver
/// is installed and `MAXV1_TEST_GPU=1`, as in CI: `Backend::under_test`).
#[test]
fn vision_decoder_and_greedy_tokens_match_transformers_on_every_backend() {
    for backend in Backend::under_test() {
        eprintln!("backend {backend}");
        let device = backend.device(None).unwrap();
        parity_on(&device, backend);
    }
}

fn parity_on(device: &burn::tensor::Device, backend: Backend) {
    use burn::tensor::{Tensor, TensorData};
    use maxv1_model::backbone::Backbone;
    use maxv1_model::text::KvCache;
    let image = image::open(fixtures().join("tiny/image.png")).unwrap().to_rgb8();
    for name in ["tied", "untied"] {
        let dir = fixtures().join("tiny").join(name);
        // Loading fails if any checkpoint tensor is left unused.
        let bb = Backbone::load(&dir, device).unwrap();
        let bytes = std::fs::read(dir.join("reference.safetensors")).unwrap();
        let r = SafeTensors::deserialize(&bytes).unwrap();
        let p = bb.prepare(&image, "You want follow the road. Every 0.5s").unwrap();
        assert_eq!(p.ids.iter().map(|&v| v as i64).collect::<Vec<_>>(), ints(&r, "input_ids"));

        let x = Tensor::<2>::from_data(
            TensorData::new(p.pixels.data.clone(), [p.pixels.patches(), p.pixels.row_len]),
            device,
        );
        let vision: Vec<f32> = bb.vlm.model.visual.forward(x, &[p.pixels.grid_thw]).into_data().try_to_vec().unwrap();
        let (d, s) = max_diff(&vision, &floats(&r, "vision_output"));
        eprintln!("{backend} {name}: vision output max |diff| {d:.2e} (scale {s:.2})");
        assert!(d <= 1e-4 * s.max(1.0), "{backend} {name}: vision output");

        let mut cache = KvCache::default();
        let out = bb.prefill(&p, &mut cache, device).unwrap();
        for (i, h) in out.hidden_states.iter().enumerate() {
            let got: Vec<f32> = h.clone().into_data().try_to_vec().unwrap();
            let (d, s) = max_diff(&got, &floats(&r, &format!("hidden_states.{i}")));
            eprintln!("{backend} {name}: hidden state {i} max |diff| {d:.2e} (scale {s:.2})");
            assert!(d <= 1e-4 * s.max(1.0), "{backend} {name}: hidden state {i}");
        }
        let logits: Vec<f32> = out.logits.into_data().try_to_vec().unwrap();
        let (d, s) = max_diff(&logits, &floats(&r, "logits"));
        eprintln!("{backend} {name}: logits max |diff| {d:.2e} (max |logit| {s:.2})");
        assert!(d <= 1e-4 * s, "{backend} {name}: logits");

        // Greedy decoding with the KV cache, one token at a time at position i + rope_delta.
        let last = &logits[(p.ids.len() - 1) * bb.config.text.vocab_size..];
        let generated = bb.greedy(&p, last, 8, &mut cache).unwrap();
        let want: Vec<u32> = ints(&r, "generated").iter().map(|&v| v as u32).collect();
        assert_eq!(generated, want, "{backend} {name}: greedy tokens");
        assert_eq!(cache.len, p.ids.len() + 7);
    }
}

#[test]
fn kv_cache_decoding_equals_full_recomputation() {
    use burn::tensor::Device;
    use maxv1_model::backbone::Backbone;
    use maxv1_model::text::KvCache;
    let device = Device::flex();
    let dir = fixtures().join("tiny/untied");
    let cfg = QwenVlConfig::from_file(&dir.join("config.json")).unwrap();
    let vlm = Backbone::load(&dir, &device).unwrap().vlm;
    let text = vlm.language_model();
    // A text-only sequence: positions are arange on all three axes.
    let ids: Vec<u32> = vec![5, 17, 42, 99, 3, 250, 77, 12, 8, 301];
    let pos = |i: usize| [i as i64; 3];
    let full = vlm.forward(
        text.embed(&ids, cfg.image_token_id, None).unwrap(),
        &(0..ids.len()).map(pos).collect::<Vec<_>>(),
        &mut KvCache::default(),
    );
    let full: Vec<f32> = full.logits.into_data().try_to_vec().unwrap();
    // Prefill 6 tokens, then 4 single steps.
    let mut cache = KvCache::default();
    let mut stepped: Vec<f32> = vlm
        .forward(
            text.embed(&ids[..6], cfg.image_token_id, None).unwrap(),
            &(0..6).map(pos).collect::<Vec<_>>(),
            &mut cache,
        )
        .logits
        .into_data()
        .try_to_vec()
        .unwrap();
    for i in 6..ids.len() {
        let o = vlm.forward(text.embed(&ids[i..=i], cfg.image_token_id, None).unwrap(), &[pos(i)], &mut cache);
        stepped.extend(o.logits.into_data().try_to_vec::<f32>().unwrap());
    }
    let (d, s) = max_diff(&stepped, &full);
    assert!(d <= 1e-5 * s.max(1.0), "cached vs full: {d}");
}
