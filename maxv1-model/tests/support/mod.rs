//! What the gradient tests share: every parameter's gradient, compared.

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::tensor::{Tensor, TensorData};
use maxv1_model::planner::MaxV1;

/// Every parameter's gradient (`None`: it has none), in the module's order.
struct Collect<'a> {
    grads: &'a GradientsParams,
    out: Vec<(ParamId, Option<Vec<f32>>)>,
}

impl ModuleVisitor for Collect<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let g = self.grads.get::<D>(param.id).map(|g| g.into_data().convert::<f32>().try_to_vec::<f32>().unwrap());
        self.out.push((param.id, g));
    }
}

fn collect(model: &MaxV1, grads: &GradientsParams) -> Vec<(ParamId, Option<Vec<f32>>)> {
    let mut c = Collect { grads, out: Vec::new() };
    model.visit(&mut c);
    c.out
}

/// A loss that weighs each output differently, so a gradient summed into the wrong row shows.
pub fn weighted_sum(t: Tensor<2>) -> Tensor<1> {
    let [r, c] = t.dims();
    let w: Vec<f32> = (0..r * c).map(|i| ((i * 7919) % 13) as f32 / 6.0 - 1.0).collect();
    (t.clone() * Tensor::<2>::from_data(TensorData::new(w, [r, c]), &t.device())).sum()
}

/// Two computations' gradients of the same loss: the same parameters have one, each within
/// `1e-4` of the largest entry of `whole`'s; returns how many have one.
pub fn assert_same_gradients(model: &MaxV1, whole: &GradientsParams, other: &GradientsParams) -> usize {
    assert_gradients_within(model, whole, other, 1e-4)
}

/// [`assert_same_gradients`] within `tolerance` (relative to the largest entry of `whole`'s).
pub fn assert_gradients_within(
    model: &MaxV1,
    whole: &GradientsParams,
    other: &GradientsParams,
    tolerance: f32,
) -> usize {
    let (a, b) = (collect(model, whole), collect(model, other));
    let mut with = 0;
    for (i, ((id, ga), (_, gb))) in a.iter().zip(&b).enumerate() {
        match (ga, gb) {
            (None, None) => {}
            (Some(ga), Some(gb)) => {
                let scale = ga.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
                let d = ga.iter().zip(gb).fold(0.0f32, |m, (x, y)| m.max((x - y).abs())) / scale;
                assert!(d < tolerance, "parameter {i} ({id}): the gradients differ by {d} relative");
                with += 1;
            }
            _ => panic!("parameter {i} ({id}): a gradient on one side only ({} / {})", ga.is_some(), gb.is_some()),
        }
    }
    with
}
