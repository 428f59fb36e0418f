//! Hand-computed values and finite-difference gradient checks of both losses.

use burn::tensor::{Device, Int, Tensor, TensorData};
use maxv1_loss::{IGNORE_INDEX, distance_loss, mask_prompt, next_token_cross_entropy};

fn scalar(t: Tensor<1>) -> f64 {
    t.into_data().try_to_vec::<f32>().unwrap()[0] as f64
}

fn t3(v: &[f32], s: [usize; 3], d: &Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(v.to_vec(), s), d)
}

fn t2(v: &[f32], s: [usize; 2], d: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v.to_vec(), s), d)
}

#[test]
fn distance_loss_by_hand() {
    let d = Device::flex();
    // B = 2, T = 3. Errors (dx, dy): sample 0: (3,4) (0,1) (1,1); sample 1: (1,0) (2,0) (5,5).
    let target = t3(&[0.0; 12], [2, 3, 2], &d);
    let pred = t3(&[3.0, 4.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0, 2.0, 0.0, 5.0, 5.0], [2, 3, 2], &d);
    // Sample 1's last step does not exist.
    let valid = t2(&[1.0, 1.0, 1.0, 1.0, 1.0, 0.0], [2, 3], &d);
    // (25 + 1 + 2) + (1 + 4) = 33, over B = 2.
    assert_eq!(scalar(distance_loss(pred.clone(), target.clone(), valid.clone(), None)), 16.5);
    // With time-decay weights a = [1, 0.5, 0.25]: (25 + 0.5 + 0.5) + (1 + 2) = 29 -> 14.5.
    assert_eq!(scalar(distance_loss(pred, target, valid, Some(&[1.0, 0.5, 0.25]))), 14.5);
}

#[test]
fn cross_entropy_by_hand() {
    let d = Device::flex();
    // B = 1, L = 3, V = 2. Position 0 predicts label 1 (token 0), position 1 predicts label 2
    // (token 1); label 0 is the prompt (ignored either way: it is never a target).
    let logits = t3(&[0.0, 0.0, 1.0, 3.0, 7.0, 7.0], [1, 3, 2], &d);
    let labels = Tensor::<2, Int>::from_data(TensorData::new(vec![IGNORE_INDEX, 0i64, 1], [1, 3]), &d);
    let ce = scalar(next_token_cross_entropy(logits.clone(), labels));
    // -log softmax([0,0])[0] = ln 2; -log softmax([1,3])[1] = ln(1 + e^-2).
    let want = (2f64.ln() + (1.0 + (-2f64).exp()).ln()) / 2.0;
    assert!((ce - want).abs() < 1e-6, "{ce} vs {want}");
    // Masking the answer's first token leaves only the second.
    let labels = Tensor::<2, Int>::from_data(TensorData::new(mask_prompt(&[5, 0, 1], 2), [1, 3]), &d);
    let ce = scalar(next_token_cross_entropy(logits, labels));
    assert!((ce - (1.0 + (-2f64).exp()).ln()).abs() < 1e-6, "{ce}");
}

/// Central differences of `f` at `x` against the autodiff gradient, element by element.
fn check_grad(x0: Vec<f32>, shape: [usize; 3], f: impl Fn(Tensor<3>) -> Tensor<1>) {
    let d = Device::flex().autodiff();
    let x = Tensor::<3>::from_data(TensorData::new(x0.clone(), shape), &d).require_grad();
    let grads = f(x.clone()).backward();
    let g = x.grad(&grads).expect("gradient").into_data().try_to_vec::<f32>().unwrap();
    let eps = 1e-2f32;
    for i in 0..x0.len() {
        let at = |delta: f32| {
            let mut v = x0.clone();
            v[i] += delta;
            scalar(f(Tensor::<3>::from_data(TensorData::new(v, shape), &d)))
        };
        let numeric = (at(eps) - at(-eps)) / (2.0 * eps as f64);
        let tol = 2e-3 * numeric.abs().max(1.0);
        assert!((numeric - g[i] as f64).abs() < tol, "element {i}: autodiff {} vs finite difference {numeric}", g[i]);
    }
}

#[test]
fn distance_loss_gradient() {
    let d = Device::flex().autodiff();
    let target = t3(&[0.5, -1.0, 2.0, 0.25, -0.75, 1.5, 3.0, 1.0, 0.0, -2.0, 1.0, 1.0], [2, 3, 2], &d);
    let valid = t2(&[1.0, 1.0, 0.0, 1.0, 0.0, 1.0], [2, 3], &d);
    let x0 = vec![1.0, 0.2, -0.3, 0.9, 1.1, -1.2, 2.5, 0.4, 0.8, -1.0, 0.3, 2.0];
    check_grad(x0, [2, 3, 2], |x| distance_loss(x, target.clone(), valid.clone(), Some(&[1.0, 0.7, 0.3])));
}

#[test]
fn cross_entropy_gradient() {
    let d = Device::flex().autodiff();
    let labels =
        Tensor::<2, Int>::from_data(TensorData::new(vec![IGNORE_INDEX, 2i64, 0, 1, IGNORE_INDEX, 1, 3, 2], [2, 4]), &d);
    let x0: Vec<f32> = (0..32).map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.3).collect();
    check_grad(x0, [2, 4, 4], |x| next_token_cross_entropy(x, labels.clone()));
}
