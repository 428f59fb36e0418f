//! Benchmarks of the nuScenes reader / index builder on a large synthetic table set, and of the
//! synthetic world's sensors. Figures and the full-scale run are in docs/benchmarks.md.
//!
//! `cargo bench -p maxv1-data --bench index`

use criterion::{Criterion, criterion_group, criterion_main};
use maxv1_data::index::{IndexOptions, build_index};
use maxv1_data::nuscenes::{LoadOptions, NuScenes, calibration};
use maxv1_data::synth::sensors::{Camera, lidar_sweep, render};
use maxv1_data::synth::world::SceneWorld;
use maxv1_data::synth::{SynthConfig, generate};

fn index(c: &mut Criterion) {
    // A tenth of v1.0-trainval: 85 scenes x 40 samples, all 12 channels with sweeps
    // (~270k sample_data, ~140 MB sample_data.json).
    let dir = tempfile::tempdir().expect("temp dir");
    let cfg = SynthConfig { scenes: 85, tables_only: true, full_rig: true, ..SynthConfig::default() };
    generate(dir.path(), &cfg, &|_| {}).expect("synthetic tables");
    let mut g = c.benchmark_group("nuscenes");
    g.sample_size(10);
    g.bench_function("load_and_index_85_scenes_full_rig", |b| {
        b.iter(|| {
            let db = NuScenes::load(dir.path(), "v1.0-synth", LoadOptions { annotations: false }).unwrap();
            let opts = IndexOptions { check_files: false, ..IndexOptions::default() };
            build_index(&db, &opts, &|_| {}).unwrap()
        })
    });
    g.finish();
}

fn sensors(c: &mut Criterion) {
    let world = SceneWorld::generate(0, 3, 21.0);
    let ego = world.ego_pose(5.0);
    let (w, h) = (256u32, 144u32);
    let k = calibration::cam_front_intrinsic(w, h);
    let cam_from = calibration::ego_from_cam_front();
    let cam = Camera { width: w, height: h, k, global_from_cam: ego * cam_from };
    let mut g = c.benchmark_group("synth");
    g.bench_function("render_cam_front_256x144", |b| b.iter(|| render(&world, 5.0, &cam)));
    g.bench_function("lidar_sweep_32x64", |b| b.iter(|| lidar_sweep(&world, 5.0, &ego, 64)));
    g.finish();
}

criterion_group!(benches, index, sensors);
criterion_main!(benches);
