//! Helpers the unit tests share.

use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;

/// A tensor of N(0, 1) values drawn from `seed`.
pub(crate) fn random<const D: usize>(shape: [usize; D], seed: u64, device: &Device) -> Tensor<D> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let n = shape.iter().product();
    Tensor::from_data(TensorData::new(crate::export::normal(&mut rng, n, 1.0), shape), device)
}

/// The largest absolute difference of two tensors.
pub(crate) fn max_diff<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
    (a - b).abs().max().into_scalar::<f32>()
}
