//! One training step on CPU (flex, f32): batch 4, teacher forcing, the L2 distance loss,
//! backward and the trainer's AdamW, on the `tiny` preset and on the mid-size config of
//! `tools/torch_speed.py` (the PyTorch side of docs/benchmarks.md). Samples/s = 4 / time.
//! First one sample's graph after the other, then through the trainer's executor (which clips
//! the global norm too): one micro-batch of 4 packed into one pass, two micro-batches of 2 one
//! after the other on one device, and side by side on two CPU replicas (data parallelism).
//!
//! `cargo bench -p maxv1-train --bench train_step` (with `MAXV1_BLAS=libopenblas.so.0`, the
//! products of at least `maxv1_model::blas::MIN_FLOPS` multiply-adds, and their gradients, go
//! through that library)

use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use criterion::{Criterion, criterion_group, criterion_main};
use maxv1_data::waypoints::HeadingCategory;
use maxv1_loss::distance_loss;
use maxv1_model::planner::{Answer, MaxV1, Mode, NUM_WAYPOINTS, Processor};
use maxv1_train::adamw::{Hyper, ResumableAdamW};
use maxv1_train::config::FirstPassMode;
use maxv1_train::examples::Example;
use maxv1_train::gradients::MultiDeviceOptim;
use maxv1_train::micro_batch::MicroBatch;
use maxv1_train::parallel::Executor;
use maxv1_train::scheduled_sampling::teacher_forcing;

const PROMPT: &str = "You are given a description of the current scene: Synthetic cruise. You want . You are a \
responsible driver, you need to follow the rules of the road and stay safe as efficiently as possible.";

fn bench(c: &mut Criterion) {
    maxv1_model::blas::from_env().unwrap();
    let device = Device::flex().autodiff();
    for name in ["tiny", "mid"] {
        let tmp = tempfile::tempdir().unwrap();
        let img = maxv1_model::presets::bench_model(name, tmp.path()).unwrap();
        let proc = Processor::from_dir(tmp.path(), Mode::Regression, false).unwrap();
        let mut model = Some(MaxV1::load(tmp.path(), &proc, 0, &device).unwrap());
        let s = proc.encode(&img, PROMPT, Answer::Waypoints).unwrap();
        eprintln!("{name}: {} tokens, image grid {:?}", s.ids.len(), s.pixels.grid_thw);
        let target: [[f32; 2]; NUM_WAYPOINTS] = std::array::from_fn(|t| [3.0 * (t + 1) as f32, 0.1 * t as f32]);
        // The trainer's AdamW (Burn's update, one pass per f32 parameter on flex).
        let hyper = Hyper { betas: [0.9, 0.999], epsilon: 1e-5, weight_decay: 0.0 };
        let mut optim = ModuleOptimizer::from(ResumableAdamW::new(hyper));
        let mut g = c.benchmark_group(format!("train_step_{name}"));
        g.sample_size(10);
        g.bench_function("batch4_one_sample_at_a_time", |b| {
            b.iter(|| {
                let m = model.take().unwrap();
                let mut losses = Vec::new();
                for _ in 0..4 {
                    let prev = teacher_forcing(&target);
                    let t = |v: &[[f32; 2]; NUM_WAYPOINTS]| {
                        Tensor::<2>::from_data(
                            TensorData::new(v.iter().flatten().copied().collect::<Vec<_>>(), [10, 2]),
                            &device,
                        )
                    };
                    let pred = m.forward_waypoints(&s, t(&prev)).unwrap();
                    let valid = Tensor::<2>::ones([1, NUM_WAYPOINTS], &device);
                    losses.push(distance_loss(pred.unsqueeze_dim(0), t(&target).unsqueeze_dim(0), valid, None));
                }
                let loss = Tensor::cat(losses, 0).sum().div_scalar(4.0);
                let grads = GradientsParams::from_grads(loss.backward(), &m);
                model = Some(optim.step(1e-5, m, grads));
            })
        });
        let example = Example {
            token: "bench".into(),
            category: HeadingCategory::Straight,
            sample: s.clone(),
            target,
            valid: [true; NUM_WAYPOINTS],
        };
        // Micro-batch `index` of `n` samples in a step of `of` micro-batches.
        let micro = |index: usize, n: usize, of: usize| MicroBatch {
            index,
            examples: vec![example.clone(); n],
            mode: Mode::Regression,
            p_ss: 0.0,
            first_pass: FirstPassMode::Sequential,
            seed: 0,
            step: 0,
            first: n * index,
            divisor: of as f32,
            checkpointed: false,
        };
        let one = Executor::new(std::slice::from_ref(&device), MultiDeviceOptim::Main);
        let two = Executor::new(&[device.clone(), device.clone()], MultiDeviceOptim::Main);
        for (what, executor, batches) in [
            ("batch4_packed", &one, vec![micro(0, 4, 1)]),
            ("batch4_as_2x2_one_device", &one, vec![micro(0, 2, 2), micro(1, 2, 2)]),
            ("batch4_as_2x2_two_replicas", &two, vec![micro(0, 2, 2), micro(1, 2, 2)]),
        ] {
            g.bench_function(what, |b| {
                b.iter(|| {
                    let m = model.take().unwrap();
                    let grads = executor.run(&m, batches.clone(), &mut |_| Ok(())).unwrap();
                    model = Some(grads.apply(&mut optim, 1e-5, m));
                })
            });
        }
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
