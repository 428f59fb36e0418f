//! A micro-batch packed into one pass gives each sample what it gives alone: the waypoints (or
//! the text baseline's logits) and every parameter's gradient, over samples whose images and
//! prompts differ in size (ragged vision windows, prompts of different lengths), and a pack that
//! does not add up is refused.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use maxv1_model::ModelError;
use maxv1_model::planner::{Answer, MaxV1, Mode, NUM_WAYPOINTS, Processor, Sample};

mod support;
use support::{assert_same_gradients, weighted_sum};

fn tied() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny/tied")
}

/// The tied fixture's processor in `mode` and its planner on `device` (head seed 7).
fn planner(mode: Mode, device: &Device) -> (Processor, MaxV1) {
    let proc = Processor::from_dir(&tied(), mode, false).unwrap();
    let model = MaxV1::load(&tied(), &proc, 7, device).unwrap();
    (proc, model)
}

/// The fixture's 168x112 frame, and a 224x140 resize of it (16 x 10 patches: windows cut at
/// the right and bottom edges).
fn images() -> [image::RgbImage; 2] {
    let img = image::open(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny/image.png")).unwrap();
    let wide = img.resize_exact(224, 140, image::imageops::FilterType::Triangle);
    [img.to_rgb8(), wide.to_rgb8()]
}

fn samples(proc: &Processor) -> Vec<Sample> {
    let [small, wide] = images();
    let prompts = [
        (&small, "You want turn left. Output the trajectory."),
        (&wide, "You want go straight, the road ahead bends to the right after the crossing."),
        (&small, "Stop."),
    ];
    prompts.iter().map(|(img, p)| proc.encode(img, p, Answer::Waypoints).unwrap()).collect()
}

/// Distinct inputs per sample: `[10, 2]` for sample `k`.
fn prev(k: usize, device: &Device) -> Tensor<2> {
    let v: Vec<f32> = (0..2 * NUM_WAYPOINTS).map(|i| (i as f32 * 0.37 - 1.5) * (k as f32 + 1.0)).collect();
    Tensor::from_data(TensorData::new(v, [NUM_WAYPOINTS, 2]), device)
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// Largest difference relative to the largest magnitude (one product over the pack against one
/// per sample: other kernel blockings, the same function to f32 rounding).
fn rel_diff(a: &[f32], b: &[f32]) -> f32 {
    let scale = a.iter().chain(b).fold(1.0f32, |m, v| m.max(v.abs()));
    a.iter().zip(b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}

#[test]
fn a_packed_micro_batch_gives_each_sample_its_own_waypoints_and_gradients() {
    let device = Device::flex().autodiff();
    let (proc, model) = planner(Mode::Regression, &device);
    let all = samples(&proc);
    let refs: Vec<&Sample> = all.iter().collect();
    assert!(all[0].prompt_len != all[1].prompt_len && all[1].prompt_len != all[2].prompt_len);
    assert_ne!(all[0].pixels.grid_thw, all[1].pixels.grid_thw);

    // One sample at a time, the loss summed over the samples.
    let alone: Vec<Tensor<2>> =
        all.iter().enumerate().map(|(k, s)| model.forward_waypoints(s, prev(k, &device)).unwrap()).collect();
    let loss = alone.iter().map(|p| weighted_sum(p.clone())).reduce(|a, b| a + b).unwrap();
    let one_by_one = GradientsParams::from_grads(loss.backward(), &model);

    let cache = model.packed_prompt_cache(&refs, model.packed_vision_features(&refs).unwrap()).unwrap();
    assert_eq!(cache.seq_lens(), all.iter().map(|s| s.prompt_len).collect::<Vec<_>>());
    let fed = Tensor::stack((0..all.len()).map(|k| prev(k, &device)).collect(), 0);
    let packed = model.packed_waypoints_after(&refs, fed.clone(), &cache).unwrap();
    assert_eq!(packed.dims(), [3, NUM_WAYPOINTS, 2]);
    for (k, p) in alone.iter().enumerate() {
        let (a, b) = (values(p.clone()), values(packed.clone().narrow(0, k, 1)));
        assert!(rel_diff(&a, &b) <= 1e-5, "sample {k}: {a:?} vs {b:?}");
    }
    // Scheduled sampling's first pass reads the same cache without its graph.
    let inference = model.valid();
    let first = inference.packed_waypoints_after(&refs, fed.inner(), &cache.without_autodiff()).unwrap();
    assert!(rel_diff(&values(first), &values(packed.clone())) <= 1e-5);
    // The cache is left as it was: the same pass again gives the same waypoints.
    let again =
        model.packed_waypoints_after(&refs, Tensor::stack((0..3).map(|k| prev(k, &device)).collect(), 0), &cache);
    assert_eq!(values(again.unwrap()), values(packed.clone()));

    let loss = (0..all.len()).map(|k| weighted_sum(packed.clone().narrow(0, k, 1).squeeze_dim(0))).reduce(|a, b| a + b);
    let together = GradientsParams::from_grads(loss.unwrap().backward(), &model);
    let params = burn::module::list_param_ids(&model).len();
    assert_eq!(assert_same_gradients(&model, &one_by_one, &together), params);
}

/// The sequential pass (scheduled sampling's first pass read literally): fed its own
/// predictions it is inference, and fed inputs chosen regardless of them it is the one-pass
/// placeholders of those inputs; `feed` hears the prediction of the placeholder before.
#[test]
fn a_sequential_pass_feeds_each_placeholder_what_feed_chose_after_the_one_before() {
    let device = Device::flex();
    let (proc, model) = planner(Mode::Regression, &device);
    let all = samples(&proc);
    let refs: Vec<&Sample> = all.iter().collect();
    let cache = model.packed_prompt_cache(&refs, model.packed_vision_features(&refs).unwrap()).unwrap();
    let flat = |w: &[[f32; 2]; NUM_WAYPOINTS]| w.iter().flatten().copied().collect::<Vec<f32>>();

    let mut heard = Vec::new();
    let own = model
        .packed_waypoints_fed(&refs, &cache, |t, predicted| {
            heard.push((t, predicted.to_vec()));
            predicted.to_vec()
        })
        .unwrap();
    for (k, s) in all.iter().enumerate() {
        let alone = model.decode_waypoints(s).unwrap();
        assert!(rel_diff(&flat(&own[k]), &flat(&alone)) <= 1e-5, "sample {k}: {:?} vs {alone:?}", own[k]);
    }
    assert_eq!(heard.iter().map(|(t, _)| *t).collect::<Vec<_>>(), (1..NUM_WAYPOINTS).collect::<Vec<_>>());
    for (t, predicted) in &heard {
        assert_eq!(predicted, &own.iter().map(|w| w[t - 1]).collect::<Vec<_>>(), "heard at {t}");
    }

    // Inputs that ignore the predictions: the rows of `prev`, placeholder 0 fed (0, 0).
    let chosen = |k: usize, t: usize| -> [f32; 2] {
        let v = values(prev(k, &device));
        if t == 0 { [0.0, 0.0] } else { [v[2 * t], v[2 * t + 1]] }
    };
    let fixed = model.packed_waypoints_fed(&refs, &cache, |t, _| (0..3).map(|k| chosen(k, t)).collect()).unwrap();
    let rows: Vec<f32> = (0..3).flat_map(|k| (0..NUM_WAYPOINTS).flat_map(move |t| chosen(k, t))).collect();
    let fed = Tensor::<3>::from_data(TensorData::new(rows, [3, NUM_WAYPOINTS, 2]), &device);
    let once = values(model.packed_waypoints_after(&refs, fed, &cache).unwrap());
    let fixed: Vec<f32> = fixed.iter().flat_map(flat).collect();
    assert!(rel_diff(&fixed, &once) <= 1e-5, "{fixed:?} vs {once:?}");

    // A feed that answers for the wrong number of samples is refused, naming both.
    let e = model.packed_waypoints_fed(&refs, &cache, |_, _| vec![[0.0; 2]; 2]).unwrap_err().to_string();
    assert!(e.contains("2 waypoints fed to 3 samples"), "{e}");
    let e = model.packed_waypoints_fed(&refs[..2], &cache, |_, p| p.to_vec()).unwrap_err().to_string();
    assert!(e.contains("for prompts of"), "{e}");
}

#[test]
fn a_packed_text_batch_gives_each_sample_its_own_answer_logits_and_gradients() {
    let device = Device::flex().autodiff();
    let (proc, model) = planner(Mode::Text, &device);
    let [small, wide] = images();
    let all: Vec<Sample> = [
        (&small, "You want turn left.", "[(1.2, 0.1), (2.5, 0.4)]"),
        (&wide, "You want go straight, then stop at the light.", "[(0.3, 0.0)]"),
    ]
    .iter()
    .map(|(img, p, a)| proc.encode(img, p, Answer::Text(a)).unwrap())
    .collect();
    let refs: Vec<&Sample> = all.iter().collect();
    let alone: Vec<Tensor<2>> = all.iter().map(|s| model.answer_logits(s).unwrap()).collect();
    let loss = alone.iter().map(|l| weighted_sum(l.clone())).reduce(|a, b| a + b).unwrap();
    let one_by_one = GradientsParams::from_grads(loss.backward(), &model);
    let packed = model.packed_answer_logits(&refs).unwrap();
    assert_eq!(packed.len(), 2);
    for (k, (a, b)) in alone.iter().zip(&packed).enumerate() {
        assert_eq!(a.dims(), b.dims(), "sample {k}");
        let (a, b) = (values(a.clone()), values(b.clone()));
        assert!(rel_diff(&a, &b) <= 1e-5, "sample {k}");
    }
    let loss = packed.into_iter().map(weighted_sum).reduce(|a, b| a + b).unwrap();
    let together = GradientsParams::from_grads(loss.backward(), &model);
    // Every parameter but the waypoint head's, which the text baseline does not use.
    let params = burn::module::list_param_ids(&model).len() - burn::module::list_param_ids(&model.waypoint_head).len();
    assert_eq!(assert_same_gradients(&model, &one_by_one, &together), params);
}

#[test]
fn a_pack_that_does_not_add_up_is_refused() {
    let device = Device::flex();
    let (proc, model) = planner(Mode::Regression, &device);
    let all = samples(&proc);
    let refs: Vec<&Sample> = all.iter().collect();
    let features = model.packed_vision_features(&refs).unwrap();
    let pack = |err: ModelError| match err {
        ModelError::Pack(m) => m,
        other => panic!("not a pack error: {other}"),
    };
    // Two images' features for three samples.
    let m = pack(model.packed_prompt_cache(&refs, features[..2].to_vec()).unwrap_err());
    assert!(m.contains("2 images' features for 3 samples"), "{m}");
    let cache = model.packed_prompt_cache(&refs[..2], features[..2].to_vec()).unwrap();
    let fed = |b: usize| Tensor::<3>::zeros([b, NUM_WAYPOINTS, 2], &device);
    // Three samples' placeholders over two samples' prompts.
    let m = pack(model.packed_waypoints_after(&refs, fed(3), &cache).unwrap_err());
    assert!(
        m.contains(&format!("for prompts of [{}, {}, {}]", all[0].prompt_len, all[1].prompt_len, all[2].prompt_len)),
        "{m}"
    );
    // The right prompts, one sample's waypoints short.
    let m = pack(model.packed_waypoints_after(&refs[..2], fed(1), &cache).unwrap_err());
    assert!(m.contains("[1, 10, 2] for 2 samples"), "{m}");
    // The decoder's rows against the sequences' lengths.
    let lm = model.vlm.language_model();
    let x = lm.embed(&[5, 6, 7], 0, None).unwrap();
    let mut fresh = maxv1_model::text::PackedKvCache::default();
    let m = pack(lm.hidden_packed(x.clone(), &[[0; 3]; 3], &[2, 2], &mut fresh).unwrap_err());
    assert!(m.contains("3 rows and 3 positions for sequences of [2, 2]"), "{m}");
    let m = pack(lm.hidden_packed(x.clone(), &[[0; 3]; 3], &[3, 0], &mut fresh).unwrap_err());
    assert!(m.contains("each at least 1"), "{m}");
    lm.hidden_packed(x.clone(), &[[0; 3]; 3], &[1, 2], &mut fresh).unwrap();
    let m = pack(lm.hidden_packed(x, &[[0; 3]; 3], &[3], &mut fresh).unwrap_err());
    assert!(m.contains("a cache of 2 sequences for 1 sequences"), "{m}");
}
