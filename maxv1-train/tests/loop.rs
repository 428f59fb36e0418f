//! The training loop's guarantees: exact resume, balanced and scheduled sampling applied,
//! divergence stops with the last good checkpoint, Ctrl-C checkpoints, runs are not overwritten.

mod common;

use std::collections::BTreeMap;
use std::sync::atomic::AtomicBool;

use common::steps;
use maxv1_data::prompt::PromptBuilder;
use maxv1_data::sampler::{BalancedSampler, SamplingMode};
use maxv1_train::TrainError;
use maxv1_train::checkpoint::resolve;
use maxv1_train::config::TrainConfig;
use maxv1_train::examples::ExampleSource;
use maxv1_train::trainer::{Quiet, run_config, train};

#[test]
fn ten_plus_resume_plus_ten_equals_twenty() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, index, _) = common::world(tmp.path(), 2, 12, 5);
    let base =
        TrainConfig { max_steps: Some(20), epochs: 10, ..common::tiny_run(&root, &index, &tmp.path().join("a")) };
    let no = AtomicBool::new(false);
    let a = train(&base, false, &mut Quiet, &no).unwrap();
    assert_eq!(a.steps, 20);

    let b_cfg = TrainConfig { max_steps: Some(10), out: tmp.path().join("b"), ..base.clone() };
    train(&b_cfg, false, &mut Quiet, &no).unwrap();
    // Resume as the CLI does: the run's own configuration, with a new step budget.
    let resumed = TrainConfig { max_steps: Some(20), ..run_config(&b_cfg.out).unwrap() };
    let b = train(&resumed, true, &mut Quiet, &no).unwrap();
    assert_eq!(b.steps, 20);

    let la = steps(&base.out);
    let lb = steps(&b_cfg.out);
    assert_eq!(la.len(), 20);
    assert_eq!(lb.len(), 20, "the resumed run logs steps 11-20 once");
    for (x, y) in la.iter().zip(&lb) {
        assert_eq!((x.step, x.loss, x.lr, x.p_ss, &x.categories), (y.step, y.loss, y.lr, y.p_ss, &y.categories));
    }
    let weights = |run: &std::path::Path| std::fs::read(resolve(run).unwrap().join("model.safetensors")).unwrap();
    assert!(weights(&base.out) == weights(&b_cfg.out), "final weights differ");
    let head = |run: &std::path::Path| std::fs::read(resolve(run).unwrap().join("waypoint_head.safetensors")).unwrap();
    assert!(head(&base.out) == head(&b_cfg.out));
    // The loss went down (over five steps at either end: one step's loss is one batch's, which
    // moves by 100x from batch to batch here), and a loss curve was drawn.
    let mean = |l: &[maxv1_train::trainer::StepLog]| l.iter().map(|x| x.loss).sum::<f64>() / l.len() as f64;
    let (first, last) = (mean(&la[..5]), mean(&la[15..]));
    assert!(last < 0.1 * first, "{first} -> {last}");
    assert!(base.out.join("loss_curve.png").is_file());
}

#[test]
fn balanced_and_scheduled_sampling_are_applied() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, index, records) = common::world(tmp.path(), 3, 10, 2);
    // What training draws from: the scenes' last keyframes have no future and are left out.
    let records = common::trainable(&records);
    let n = records.len();
    let cfg = TrainConfig { epochs: 3, batch_size: n / 2, ..common::tiny_run(&root, &index, &tmp.path().join("r")) };
    train(&cfg, false, &mut Quiet, &AtomicBool::new(false)).unwrap();
    let logs = steps(&cfg.out);
    assert_eq!(logs.len(), 6, "2 steps per epoch");
    // p_ss follows the paper's schedule, and about that share of inputs came from predictions.
    for (l, p) in logs.iter().zip([0.4, 0.4, 0.5, 0.5, 0.6, 0.6]) {
        assert!((l.p_ss - p).abs() < 1e-12, "step {}: p_ss {}", l.step, l.p_ss);
        assert!(l.ss_fraction > 0.0 && l.ss_fraction < 1.0, "step {}: {}", l.step, l.ss_fraction);
    }
    let fed: f64 = logs.iter().map(|l| l.ss_fraction).sum::<f64>() / 6.0;
    assert!((fed - 0.5).abs() < 0.15, "mean share fed predictions {fed}");
    // The samples drawn are exactly the balanced sampler's draws, epoch by epoch.
    let cats: Vec<_> = records.iter().map(|r| r.category).collect();
    let sampler = BalancedSampler::new(&cats, SamplingMode::WithReplacement, cfg.seed);
    for epoch in 0..3 {
        let order = sampler.epoch(epoch);
        let mut want: BTreeMap<String, usize> = BTreeMap::new();
        for &i in &order[..2 * (n / 2)] {
            *want.entry(records[i].category.name().to_string()).or_default() += 1;
        }
        let mut got: BTreeMap<String, usize> = BTreeMap::new();
        for l in &logs[2 * epoch as usize..2 * epoch as usize + 2] {
            for (k, v) in &l.categories {
                *got.entry(k.clone()).or_default() += v;
            }
        }
        assert_eq!(got, want, "epoch {epoch}");
    }
    // With scheduled sampling off, every input is the ground truth.
    let off = TrainConfig {
        max_steps: Some(1),
        out: tmp.path().join("off"),
        scheduled_sampling: maxv1_train::config::ScheduledSamplingConfig { enabled: false, ..Default::default() },
        ..cfg
    };
    train(&off, false, &mut Quiet, &AtomicBool::new(false)).unwrap();
    assert_eq!(steps(&off.out)[0].ss_fraction, 0.0);
    assert_eq!(steps(&off.out)[0].p_ss, 0.0);
}

#[test]
fn divergence_stops_with_the_last_good_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, index, _) = common::world(tmp.path(), 1, 12, 3);
    // On one device, and on two replicas (the loss is checked as the workers report it).
    for (name, devices) in [("nan", vec![]), ("nan-parallel", vec![0, 0])] {
        let cfg = TrainConfig {
            lr: 1e30,
            grad_clip: None,
            max_steps: Some(6),
            epochs: 6,
            checkpoint_every: 1,
            devices,
            ..common::tiny_run(&root, &index, &tmp.path().join(name))
        };
        match train(&cfg, false, &mut Quiet, &AtomicBool::new(false)) {
            Err(TrainError::Diverged { step, loss, last_checkpoint }) => {
                assert!(!loss.is_finite());
                let ckpt = last_checkpoint.expect("step 1 was checkpointed");
                assert!(ckpt.ends_with(format!("step-{:07}", step - 1)), "{} at step {step}", ckpt.display());
                assert!(ckpt.join("model.safetensors").is_file());
                let msg = TrainError::Diverged { step, loss, last_checkpoint: Some(ckpt) }.to_string();
                assert!(msg.contains("last good checkpoint"), "{msg}");
            }
            other => panic!("{name}: expected divergence, got {other:?}"),
        }
    }
}

#[test]
fn stop_flag_checkpoints_and_an_existing_run_is_not_overwritten() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, index, _) = common::world(tmp.path(), 1, 12, 4);
    let cfg = TrainConfig { max_steps: Some(50), epochs: 50, ..common::tiny_run(&root, &index, &tmp.path().join("s")) };
    let s = train(&cfg, false, &mut Quiet, &AtomicBool::new(true)).unwrap();
    assert!(s.interrupted);
    assert_eq!(s.steps, 1);
    assert!(resolve(&cfg.out).unwrap().ends_with("step-0000001"));
    let e = train(&cfg, false, &mut Quiet, &AtomicBool::new(false)).unwrap_err();
    assert!(matches!(&e, TrainError::RunExists { dir, earlier } if dir == &cfg.out && earlier.is_empty()), "{e}");
    assert!(e.to_string().contains("already holds a training run"), "{e}");
}

#[test]
fn gradient_checkpointing_gives_the_same_losses() {
    // Full fine-tuning with scheduled sampling, LoRA, and the text baseline: each run with and
    // without the layer-at-a-time backward, 3 steps, the losses after each update compared.
    let tmp = tempfile::tempdir().unwrap();
    let (root, index, _) = common::world(tmp.path(), 1, 12, 6);
    let lora = maxv1_train::lora::LoraConfig {
        rank: 4,
        alpha: 8.0,
        targets: vec!["v_proj".into(), "up_proj".into()],
        vision: false,
    };
    let run = |name: &str| TrainConfig {
        max_steps: Some(3),
        epochs: 3,
        ..common::tiny_run(&root, &index, &tmp.path().join(name))
    };
    let variants = [
        ("full", run("full")),
        ("lora", TrainConfig { lora: Some(lora), ..run("lora") }),
        ("text", TrainConfig { mode: maxv1_model::planner::Mode::Text, ..run("text") }),
    ];
    let no = AtomicBool::new(false);
    for (what, base) in variants {
        assert!(
            base.scheduled_sampling.enabled && base.scheduled_sampling.start > 0.0,
            "{what}: the first pass runs too"
        );
        let ckpt = TrainConfig { gradient_checkpointing: true, out: base.out.with_extension("ckpt"), ..base.clone() };
        train(&base, false, &mut Quiet, &no).unwrap();
        train(&ckpt, false, &mut Quiet, &no).unwrap();
        let (a, b) = (steps(&base.out), steps(&ckpt.out));
        assert_eq!(a.len(), 3, "{what}");
        assert_eq!(a.len(), b.len(), "{what}");
        for (a, b) in a.iter().zip(b.iter()) {
            assert!(
                (a.loss - b.loss).abs() <= 1e-5 * a.loss.abs().max(1.0),
                "{what}, step {}: {} vs {}",
                a.step,
                a.loss,
                b.loss
            );
        }
        // The updates moved the model: a test of equal losses that a frozen model would pass is none.
        assert_ne!(a[0].loss, a[2].loss, "{what}");
    }
}

#[test]
fn fusion_trains_and_predicts_on_rgbd() {
    use maxv1_model::planner::{MaxV1, Mode, Processor};
    use maxv1_model::preprocess::resized_size;
    use maxv1_train::examples::DepthSource;

    let tmp = tempfile::tempdir().unwrap();
    let (root, index, records) = common::world(tmp.path(), 1, 12, 8);
    // The synthetic sweeps project into the camera at the model's image size.
    let depth = DepthSource::nuscenes(&root, None).unwrap();
    let proc = Processor::from_dir(
        &{
            let d = tmp.path().join("tiny");
            maxv1_model::presets::write_tiny(&d, 0).unwrap();
            d
        },
        Mode::Regression,
        true,
    )
    .unwrap();
    let (w, h) = resized_size(128, 72, &proc.image_processor).unwrap();
    let map = depth.depth(&records[0], &root, w, h).unwrap();
    assert_eq!(map.len(), (w * h) as usize);
    assert!(map.iter().filter(|d| **d > 0.0).count() > 20, "the sweep lands in the image");

    let cfg = TrainConfig {
        fusion: true,
        max_steps: Some(2),
        epochs: 2,
        ..common::tiny_run(&root, &index, &tmp.path().join("f"))
    };
    train(&cfg, false, &mut Quiet, &AtomicBool::new(false)).unwrap();
    let ckpt = resolve(&cfg.out).unwrap();
    let back = Processor::from_dir(&ckpt, Mode::Regression, false).unwrap();
    assert!(back.settings.fusion && back.config.vision.in_channels == 4);
    let model = MaxV1::load(&ckpt, &back, 0, &burn::tensor::Device::flex()).unwrap();
    let src = ExampleSource {
        records: records.clone(),
        dataroot: root.clone(),
        prompts: PromptBuilder { description: maxv1_data::prompt::Description::Omitted },
        depth: Some(depth),
    };
    let ex = src.load(&back, 0, false).unwrap();
    assert_eq!(ex.sample.pixels.row_len, 4 * 2 * 14 * 14);
    assert!(model.decode_waypoints(&ex.sample).unwrap().iter().flatten().all(|v| v.is_finite()));
    // A run that asks for RGB from an RGB-D checkpoint is refused by name.
    let e = refused_run_on(&ckpt, &root, &index, &tmp.path().join("g"));
    assert!(e.contains("fusion true") && e.contains("fusion false"), "{e}");
}

/// The error a tiny run fine-tuning the checkpoint `ckpt` stops with.
fn refused_run_on(
    ckpt: &std::path::Path,
    root: &std::path::Path,
    index: &std::path::Path,
    out: &std::path::Path,
) -> String {
    let cfg = TrainConfig {
        model: Some(maxv1_model::hub::ModelSource::Dir(ckpt.to_path_buf())),
        ..common::tiny_run(root, index, out)
    };
    train(&cfg, false, &mut Quiet, &AtomicBool::new(false)).unwrap_err().to_string()
}

#[test]
fn max_steps_overrides_the_epoch_count_as_in_transformers() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, index, records) = common::world(tmp.path(), 3, 10, 2);
    let batch = common::trainable(&records).len() / 2;
    // Two steps make an epoch; five steps run into a third epoch although `epochs` is 1.
    let cfg = TrainConfig {
        epochs: 1,
        max_steps: Some(5),
        batch_size: batch,
        ..common::tiny_run(&root, &index, &tmp.path().join("r"))
    };
    let s = train(&cfg, false, &mut Quiet, &AtomicBool::new(false)).unwrap();
    assert_eq!(s.steps, 5);
    let epochs: Vec<usize> = steps(&cfg.out).iter().map(|l| l.epoch).collect();
    assert_eq!(epochs, [0, 0, 1, 1, 2]);
    // Without it, `epochs` decides.
    let cfg = TrainConfig { max_steps: None, epochs: 2, out: tmp.path().join("e"), ..cfg };
    assert_eq!(train(&cfg, false, &mut Quiet, &AtomicBool::new(false)).unwrap().steps, 4);
}

#[test]
fn the_image_position_is_the_checkpoints_and_a_run_on_it_must_agree() {
    use maxv1_model::chat::ImagePosition;
    let tmp = tempfile::tempdir().unwrap();
    let (root, index, _) = common::world(tmp.path(), 2, 6, 3);
    let cfg = TrainConfig {
        max_steps: Some(2),
        image_position: ImagePosition::AfterText,
        ..common::tiny_run(&root, &index, &tmp.path().join("r"))
    };
    train(&cfg, false, &mut Quiet, &AtomicBool::new(false)).unwrap();
    let ckpt = resolve(&cfg.out).unwrap();
    let settings: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ckpt.join("maxv1.json")).unwrap()).unwrap();
    assert_eq!(settings["image_position"], "after_text");
    // Inference opens it with the image after the text, as it was trained.
    let p = maxv1_model::planner::Processor::from_dir(&ckpt, maxv1_model::planner::Mode::Regression, false).unwrap();
    assert_eq!(p.settings.image_position, ImagePosition::AfterText);
    // Fine-tuning it with the image before the text is refused by name.
    let e = refused_run_on(&ckpt, &root, &index, &tmp.path().join("g"));
    assert!(e.contains("image position AfterText") && e.contains("image position BeforeText"), "{e}");
}

#[test]
fn samples_with_no_valid_future_are_left_out_of_training() {
    struct Info(Option<maxv1_train::trainer::RunInfo>);
    impl maxv1_train::trainer::Observer for Info {
        fn start(&mut self, i: &maxv1_train::trainer::RunInfo) {
            self.0 = Some(i.clone());
        }
    }
    let tmp = tempfile::tempdir().unwrap();
    let (root, index, records) = common::world(tmp.path(), 3, 8, 4);
    // Each scene's last keyframe has no future at all: it stays in the index.
    let none = records.iter().filter(|r| r.valid.iter().all(|v| !v)).count();
    assert!(none >= 3, "{none}");
    let cfg =
        TrainConfig { max_steps: Some(12), batch_size: 1, ..common::tiny_run(&root, &index, &tmp.path().join("r")) };
    let mut info = Info(None);
    train(&cfg, false, &mut info, &AtomicBool::new(false)).unwrap();
    let i = info.0.unwrap();
    assert_eq!((i.dropped_no_future, i.train_samples), (none, records.len() - none));
    assert_eq!(i.category_counts.iter().sum::<usize>(), records.len() - none, "nor in the category counts");
    // With one sample a step, a drawn sample without a future would log a loss of exactly 0.
    assert!(steps(&cfg.out).iter().all(|l| l.loss > 0.0));
}

/// An index record of one image with every step valid.
fn one_record(
    dataset: maxv1_data::Dataset,
    image: &str,
    waypoints: [[f64; 2]; 10],
    category: maxv1_data::waypoints::HeadingCategory,
    description: &str,
) -> maxv1_data::index::IndexRecord {
    maxv1_data::index::IndexRecord {
        dataset,
        sample_token: "s".into(),
        scene: "scene".into(),
        timestamp: 1,
        image: image.into(),
        lidar: String::new(),
        waypoints,
        valid: [true; 10],
        category,
        description: description.into(),
        instruction: String::new(),
        frame: Default::default(),
    }
}

/// The example source of that one record, images under `dataroot`, the paper's prompt.
fn one_record_source(record: maxv1_data::index::IndexRecord, dataroot: &std::path::Path) -> ExampleSource {
    ExampleSource {
        records: vec![record],
        dataroot: dataroot.to_path_buf(),
        prompts: PromptBuilder::default(),
        depth: None,
    }
}

#[test]
fn robotcar_frames_reach_the_model_demosaiced_and_cropped() {
    use maxv1_model::planner::{Mode, Processor};
    use maxv1_model::preprocess::preprocess;

    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("tiny");
    maxv1_model::presets::write_tiny(&dir, 0).unwrap();
    let proc = Processor::from_dir(&dir, Mode::Regression, false).unwrap();
    // A raw 1280x960 GBRG frame of one colour, as the RobotCar stereo camera stores it.
    let raw = image::GrayImage::from_fn(1280, 960, |x, y| {
        image::Luma([match (y % 2, x % 2) {
            (0, 0) | (1, 1) => 100,
            (0, 1) => 50,
            _ => 200,
        }])
    });
    std::fs::create_dir_all(tmp.path().join("stereo/centre")).unwrap();
    raw.save(tmp.path().join("stereo/centre/1.png")).unwrap();
    let record = one_record(
        maxv1_data::Dataset::Robotcar,
        "stereo/centre/1.png",
        [[1.0, 0.0]; 10],
        maxv1_data::waypoints::HeadingCategory::Straight,
        "",
    );
    let src = one_record_source(record, tmp.path());
    let ex = src.load(&proc, 0, false).unwrap();
    // What the model sees is the demosaiced 16:9 colour image (1280x720, R 200, G 100, B 50
    // inside), not the 4:3 mosaic read as grey.
    let rgb = maxv1_data::robotcar::load_image(&tmp.path().join("stereo/centre/1.png"), &Default::default()).unwrap();
    assert_eq!((rgb.dimensions(), rgb.get_pixel(640, 360).0), ((1280, 720), [200, 100, 50]));
    let expected = preprocess(&rgb, &proc.image_processor).unwrap();
    let grey = preprocess(&image::DynamicImage::ImageLuma8(raw).to_rgb8(), &proc.image_processor).unwrap();
    assert_eq!(ex.sample.pixels.grid_thw, expected.grid_thw);
    assert_ne!(ex.sample.pixels.grid_thw, grey.grid_thw);
    assert!(ex.sample.pixels.data == expected.data, "the model's pixels are not the demosaiced frame's");
}

#[test]
fn a_mirrored_draw_is_the_sample_seen_in_a_mirror() {
    use maxv1_data::waypoints::HeadingCategory;
    use maxv1_model::planner::{Answer, Mode, Processor};
    use maxv1_model::preprocess::preprocess;
    use maxv1_train::augment::{Draw, View};

    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("tiny");
    maxv1_model::presets::write_tiny(&dir, 0).unwrap();
    let proc = Processor::from_dir(&dir, Mode::Regression, false).unwrap();
    // Red on the left third, blue elsewhere: the two views differ in every patch row.
    let img = image::RgbImage::from_fn(256, 144, |x, _| image::Rgb(if x < 85 { [220, 20, 20] } else { [20, 20, 220] }));
    img.save(tmp.path().join("f.png")).unwrap();
    let waypoints = std::array::from_fn(|t| [2.0 * (t + 1) as f64, 0.1 * ((t + 1) * (t + 1)) as f64]);
    let record =
        one_record(maxv1_data::Dataset::Nuscenes, "f.png", waypoints, HeadingCategory::Left, "Intersection, turn left");
    let src = one_record_source(record, tmp.path());
    let plain = src.load(&proc, 0, true).unwrap();
    let m = src.load_view(&proc, Draw { index: 0, view: View::Mirrored }, true).unwrap();
    assert_eq!(m.category, HeadingCategory::Right);
    for t in 0..10 {
        assert_eq!(m.target[t], [plain.target[t][0], -plain.target[t][1]]);
    }
    assert!(plain.target[9][1] > 1.0);
    let flipped = preprocess(&image::imageops::flip_horizontal(&img), &proc.image_processor).unwrap();
    assert!(m.sample.pixels.data == flipped.data, "the mirrored pixels are not the flipped frame's");
    assert!(m.sample.pixels.data != plain.sample.pixels.data);
    // The prompt describes the mirrored scene: a right turn.
    let prompt = PromptBuilder::default().build("Intersection, turn right", "");
    let expected = proc.encode_pixels(flipped, &prompt, Answer::Waypoints).unwrap();
    assert_eq!(m.sample.ids, expected.ids);
    assert_ne!(m.sample.ids, plain.sample.ids);
}

/// Scheduled sampling's sequential first pass at p_ss = 1 feeds every placeholder the model's
/// own prediction from its own inputs before, so the trained pass is inference and its loss the
/// distance of inference's waypoints, with or without checkpointing; the teacher-forced first
/// pass at p_ss = 1 feeds predictions made from the truth, which is another loss.
#[test]
fn the_sequential_first_pass_at_p_one_trains_on_the_inference_waypoints() {
    use burn::module::Module;
    use burn::tensor::Device;
    use maxv1_data::waypoints::HeadingCategory;
    use maxv1_model::planner::{Answer, MaxV1, Mode, NUM_WAYPOINTS, Processor};
    use maxv1_train::config::FirstPassMode;
    use maxv1_train::examples::Example;
    use maxv1_train::micro_batch::{MicroBatch, micro_step};

    let tmp = tempfile::tempdir().unwrap();
    let img = maxv1_model::presets::bench_model("tiny", tmp.path()).unwrap();
    let processor = Processor::from_dir(tmp.path(), Mode::Regression, false).unwrap();
    let model = MaxV1::load(tmp.path(), &processor, 0, &Device::flex().autodiff()).unwrap();
    let sample = processor.encode(&img, "Drive.", Answer::Waypoints).unwrap();
    let target: [[f32; 2]; NUM_WAYPOINTS] = std::array::from_fn(|t| [2.0 * (t + 1) as f32, 0.3 * t as f32]);
    // A partial future: the last two steps have no ground truth (always fed the prediction).
    let valid: [bool; NUM_WAYPOINTS] = std::array::from_fn(|t| t < 8);
    let example = Example { token: "t".into(), category: HeadingCategory::Straight, sample, target, valid };
    let batch = |first_pass, checkpointed| MicroBatch {
        index: 0,
        examples: vec![example.clone(); 2],
        mode: Mode::Regression,
        p_ss: 1.0,
        first_pass,
        seed: 3,
        step: 1,
        first: 0,
        divisor: 1.0,
        checkpointed,
    };
    let inferred = model.valid().decode_waypoints(&example.sample).unwrap();
    let expected: f64 =
        (0..8).map(|t| (0..2).map(|i| f64::from(inferred[t][i] - target[t][i]).powi(2)).sum::<f64>()).sum();
    for checkpointed in [false, true] {
        let (_, o) = micro_step(&model, &batch(FirstPassMode::Sequential, checkpointed)).unwrap();
        assert!((o.loss - expected).abs() <= 1e-4 * expected, "checkpointed {checkpointed}: {} vs {expected}", o.loss);
        // Placeholders 1..=8 follow a step with ground truth: each could be, and was, fed.
        assert_eq!((o.fed, o.eligible), (16, 16));
    }
    let (_, o) = micro_step(&model, &batch(FirstPassMode::TeacherForced, false)).unwrap();
    assert!((o.loss - expected).abs() > 1e-2 * expected, "{} vs {expected}", o.loss);
}
