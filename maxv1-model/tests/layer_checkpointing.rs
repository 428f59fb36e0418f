//! The backward pass a decoder layer at a time gives the whole graph's gradients: every
//! parameter's, in both answer modes, with the vision tower training or frozen.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use maxv1_model::planner::{Answer, MaxV1, Mode, NUM_WAYPOINTS, Processor, Sample};

fn tied() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny/tied")
}

fn image() -> image::RgbImage {
    image::open(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny/image.png")).unwrap().to_rgb8()
}

const PROMPT: &str = "You want turn left. Output the trajectory.";

mod support;
use support::{assert_same_gradients, weighted_sum};

/// The checkpointed pass is given `features` (`None`: it runs the vision tower itself).
fn waypoint_gradients(model: &MaxV1, s: &Sample, device: &Device, features: Option<Tensor<2>>) -> usize {
    let prev: Vec<f32> = (0..2 * NUM_WAYPOINTS).map(|i| i as f32 * 0.37 - 1.5).collect();
    let prev = Tensor::<2>::from_data(TensorData::new(prev, [NUM_WAYPOINTS, 2]), device);
    let pred = model.forward_waypoints(s, prev.clone()).unwrap();
    let whole = GradientsParams::from_grads(weighted_sum(pred.clone()).backward(), model);
    let (pred2, pass) = model.checkpointed_waypoints(s, prev, features).unwrap();
    let (p, q) =
        (pred.into_data().try_to_vec::<f32>().unwrap(), pred2.clone().into_data().try_to_vec::<f32>().unwrap());
    // The forward pass without autodiff against the one with it: flex's kernels differ in the
    // last bits between the two, and by how much depends on the CPU's kernels (AVX2 or AVX-512),
    // so the bound is relative to the largest waypoint, not to each.
    let scale = p.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    assert!(p.iter().zip(&q).all(|(a, b)| (a - b).abs() <= 1e-5 * scale), "{p:?} vs {q:?}");
    let checkpointed = model.checkpointed_backward(pass, weighted_sum(pred2).backward()).unwrap();
    assert_same_gradients(model, &whole, &checkpointed)
}

#[test]
fn waypoint_gradients_a_layer_at_a_time_are_the_whole_graphs() {
    let device = Device::flex().autodiff();
    let proc = Processor::from_dir(&tied(), Mode::Regression, false).unwrap();
    let mut model = MaxV1::load(&tied(), &proc, 7, &device).unwrap();
    let s = proc.encode(&image(), PROMPT, Answer::Waypoints).unwrap();
    let all = burn::module::list_param_ids(&model).len();
    let vision = burn::module::list_param_ids(&model.vlm.model.visual).len();
    // Full fine-tuning: every parameter has a gradient (the head is tied to the embedding, which
    // the token lookup trains), the vision tower's through the recomputed decoder input.
    assert!(model.vision_trains());
    assert_eq!(waypoint_gradients(&model, &s, &device, None), all);
    // The vision tower frozen: its features from the forward pass are reused, and nothing below
    // the decoder input but the token embedding and the waypoint encoder trains.
    model.vlm.model.visual = model.vlm.model.visual.freeze();
    assert!(!model.vision_trains());
    assert_eq!(waypoint_gradients(&model, &s, &device, None), all - vision);
    // Given the features of scheduled sampling's first pass (the model without autodiff), as
    // the trainer does for a frozen tower: the same gradients and values (to float rounding:
    // flex's kernels without autodiff and autodiff's own differ in the last bits).
    let first_pass = model.valid().vision_features(&s).autodiff();
    assert_eq!(waypoint_gradients(&model, &s, &device, Some(first_pass.clone())), all - vision);
    let prev = Tensor::<2>::zeros([NUM_WAYPOINTS, 2], &device);
    let given = model.forward_waypoints_from(&s, prev.clone(), first_pass).unwrap().into_data();
    let own = model.forward_waypoints(&s, prev).unwrap().into_data();
    let (a, b) = (given.try_to_vec::<f32>().unwrap(), own.try_to_vec::<f32>().unwrap());
    let scale = b.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 1e-5 * scale), "{a:?} vs {b:?}");
}

#[test]
fn text_gradients_a_layer_at_a_time_are_the_whole_graphs() {
    let device = Device::flex().autodiff();
    let proc = Processor::from_dir(&tied(), Mode::Text, false).unwrap();
    let model = MaxV1::load(&tied(), &proc, 0, &device).unwrap();
    let s = proc.encode(&image(), PROMPT, Answer::Text("x 1.0 y 0.5")).unwrap();
    let whole = GradientsParams::from_grads(weighted_sum(model.answer_logits(&s).unwrap()).backward(), &model);
    let (logits, pass) = model.checkpointed_answer_logits(&s).unwrap();
    let checkpointed = model.checkpointed_backward(pass, weighted_sum(logits).backward()).unwrap();
    // The tied embedding gets its gradient twice, as the LM head (the top segment) and as the
    // token lookup (the bottom one): summed. The waypoint head is not read in text mode.
    let head = burn::module::list_param_ids(&model.waypoint_head).len();
    let all = burn::module::list_param_ids(&model).len();
    assert_eq!(assert_same_gradients(&model, &whole, &checkpointed), all - head);
}
