//! Data parallelism (Burn's multi-device train step) on the CPU: two replicas side by side
//! must give exactly the update of one device accumulating the same micro-batches, resume
//! exactly, and refuse device lists the backend cannot have.

mod common;

use std::sync::atomic::AtomicBool;

use burn::tensor::Device;
use burn::train::InferenceStep;
use common::steps;
use maxv1_data::waypoints::HeadingCategory;
use maxv1_model::planner::{Answer, MaxV1, Mode, NUM_WAYPOINTS, Processor};
use maxv1_train::checkpoint::resolve;
use maxv1_train::config::{FirstPassMode, ScheduledSamplingConfig, TrainConfig};
use maxv1_train::examples::Example;
use maxv1_train::gradients::{MultiDeviceOptim, StepGradients};
use maxv1_train::micro_batch::MicroBatch;
use maxv1_train::parallel::{Executor, Replica};
use maxv1_train::trainer::{Quiet, run_config, train};

fn files(run: &std::path::Path) -> (Vec<u8>, Vec<u8>) {
    let dir = resolve(run).unwrap();
    (
        std::fs::read(dir.join("model.safetensors")).unwrap(),
        std::fs::read(dir.join("waypoint_head.safetensors")).unwrap(),
    )
}

#[test]
fn two_replicas_equal_one_device_accumulating_their_micro_batches() {
    for first_pass in [FirstPassMode::TeacherForced, FirstPassMode::Sequential] {
        replicas_equal_one_device(first_pass);
    }
}

fn replicas_equal_one_device(first_pass: FirstPassMode) {
    let tmp = tempfile::tempdir().unwrap();
    let (root, index, _) = common::world(tmp.path(), 2, 12, 9);
    let no = AtomicBool::new(false);
    // Scheduled sampling is on (epoch 0: p_ss 0.4): its draws must follow the sample, not the
    // worker.
    let single = TrainConfig {
        max_steps: Some(6),
        epochs: 5,
        grad_accum: 2,
        scheduled_sampling: ScheduledSamplingConfig { first_pass, ..Default::default() },
        ..common::tiny_run(&root, &index, &tmp.path().join("single"))
    };
    train(&single, false, &mut Quiet, &no).unwrap();

    let parallel_cfg =
        TrainConfig { grad_accum: 1, devices: vec![0, 0], out: tmp.path().join("parallel"), ..single.clone() };
    let half = TrainConfig { max_steps: Some(3), ..parallel_cfg.clone() };
    train(&half, false, &mut Quiet, &no).unwrap();
    // Resume as the CLI does; the replicas come back from the run's configuration.
    let resumed = TrainConfig { max_steps: Some(6), ..run_config(&half.out).unwrap() };
    assert_eq!(resumed.devices, vec![0, 0]);
    train(&resumed, true, &mut Quiet, &no).unwrap();

    let (a, b) = (steps(&single.out), steps(&parallel_cfg.out));
    assert_eq!((a.len(), b.len()), (6, 6));
    for (x, y) in a.iter().zip(&b) {
        assert_eq!((x.step, x.loss, x.ss_fraction, &x.categories), (y.step, y.loss, y.ss_fraction, &y.categories));
        // Each step is batch_size x grad_accum x replicas = 4 samples, in both runs.
        assert_eq!(y.categories.values().sum::<usize>(), 4, "step {}", y.step);
    }
    assert!(a.iter().any(|s| s.ss_fraction > 0.0), "scheduled sampling was not exercised ({first_pass:?})");
    assert!(a[5].loss != a[0].loss);
    assert!(files(&single.out) == files(&parallel_cfg.out), "weights after 6 steps differ ({first_pass:?})");
}

#[test]
fn the_sharded_optimizer_spreads_the_sums_and_updates_like_the_main_device() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, index, _) = common::world(tmp.path(), 2, 12, 4);
    let no = AtomicBool::new(false);
    // grad_accum 1: each replica's sum is one micro-batch, and a + b == b + a, so the sharded
    // sums equal the main device's bit for bit (with global-norm clipping on, the default).
    let main = TrainConfig {
        max_steps: Some(4),
        epochs: 5,
        devices: vec![0, 0],
        ..common::tiny_run(&root, &index, &tmp.path().join("main"))
    };
    assert!(main.grad_clip.is_some());
    train(&main, false, &mut Quiet, &no).unwrap();
    let sharded =
        TrainConfig { multi_device_optim: MultiDeviceOptim::Sharded, out: tmp.path().join("sharded"), ..main.clone() };
    train(&sharded, false, &mut Quiet, &no).unwrap();
    let (a, b) = (steps(&main.out), steps(&sharded.out));
    assert_eq!(a.iter().map(|s| s.loss).collect::<Vec<_>>(), b.iter().map(|s| s.loss).collect::<Vec<_>>());
    assert!(files(&main.out) == files(&sharded.out), "weights after 4 steps differ");

    // And the sums really are per replica: each holds a gradient for every trained tensor.
    let dir = tmp.path().join("m");
    let img = maxv1_model::presets::bench_model("tiny", &dir).unwrap();
    let processor = Processor::from_dir(&dir, Mode::Regression, false).unwrap();
    let device = Device::flex().autodiff();
    let model = MaxV1::load(&dir, &processor, 0, &device).unwrap();
    let sample = processor.encode(&img, "Drive.", Answer::Waypoints).unwrap();
    let example = Example {
        token: "t".into(),
        category: HeadingCategory::Straight,
        sample,
        target: std::array::from_fn(|t| [t as f32, 0.0]),
        valid: [true; NUM_WAYPOINTS],
    };
    let micro = |index: usize| MicroBatch {
        index,
        examples: vec![example.clone()],
        mode: Mode::Regression,
        p_ss: 0.0,
        first_pass: FirstPassMode::Sequential,
        seed: 0,
        step: 0,
        first: index,
        divisor: 2.0,
        checkpointed: false,
    };
    let executor = Executor::new(&[device.clone(), device.clone()], MultiDeviceOptim::Sharded);
    let tensors = burn::module::list_param_ids(&model).len();
    let mut losses = Vec::new();
    let grads = executor
        .run(&model, vec![micro(0), micro(1)], &mut |o| {
            losses.push(o.loss);
            Ok(())
        })
        .unwrap();
    // The same loss without gradients (burn-train's inference step of a replica).
    let replica = Replica { model: model.clone() };
    let eval = InferenceStep::step(&replica, micro(0)).0.unwrap();
    assert!(losses.len() == 2 && losses[0] == losses[1] && losses[0] > 0.0, "{losses:?}");
    // To the last bits: the step without autodiff runs flex's kernels in another order (on
    // AVX2 cores it comes out one f32 ulp away, on AVX-512 ones equal).
    assert!((eval.loss - losses[0]).abs() <= 1e-6 * losses[0].abs(), "{} vs {}", eval.loss, losses[0]);
    // A micro-batch a worker cannot run comes back as an error naming the cause (a sample
    // without its waypoint placeholders), and the step stops.
    let bad = MicroBatch {
        examples: vec![Example { sample: processor.encode(&img, "Drive.", Answer::None).unwrap(), ..example.clone() }],
        ..micro(1)
    };
    let e = executor.run(&model, vec![micro(0), bad], &mut |_| Ok(())).err().expect("a failed micro-batch").to_string();
    assert!(e.starts_with("multi-device training:") && e.contains("waypoint placeholders"), "{e}");
    match grads {
        StepGradients::Sharded { grads, .. } => {
            assert_eq!(grads.grads.len(), 2);
            for (g, _) in &grads.grads {
                assert_eq!(g.len(), tensors);
            }
        }
        StepGradients::Main(_) => panic!("sharded executor summed on the main device"),
    }
}

#[test]
fn device_lists_the_backend_cannot_have_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, index, _) = common::world(tmp.path(), 1, 6, 1);
    let no = AtomicBool::new(false);
    let base = TrainConfig { max_steps: Some(1), ..common::tiny_run(&root, &index, &tmp.path().join("r")) };
    let e =
        train(&TrainConfig { devices: vec![0, 1], ..base.clone() }, false, &mut Quiet, &no).unwrap_err().to_string();
    assert!(e.contains("flex has one device (0), not device 1"), "{e}");
    // One entry is the single-device run on that device, checked the same way.
    let e = train(&TrainConfig { devices: vec![1], ..base }, false, &mut Quiet, &no).unwrap_err().to_string();
    assert!(e.contains("flex has one device (0), not device 1"), "{e}");
}
