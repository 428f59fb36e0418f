//! Speed of Algorithm 1 on a real-size sweep (34,688 points, a nuScenes LIDAR_TOP keyframe)
//! into a 1600x900 depth map, against the time to zero that map. Figures in docs/benchmarks.md.
//!
//! `cargo bench -p maxv1-fusion --bench projector`

use std::time::Instant;

use criterion::{Criterion, criterion_group, criterion_main};
use maxv1_data::nuscenes::calibration;
use maxv1_data::pointcloud::{PointCloud, PointLayout, map_points, read_points, write_points};
use maxv1_data::synth::sensors::lidar_sweep;
use maxv1_data::synth::world::SceneWorld;
use maxv1_fusion::camera::{LidarToCamera, NuScenesChain};
use maxv1_fusion::depth::{DepthMap, DepthOptions, DepthProjector, depth_map};

const REAL_SWEEP_POINTS: usize = 34_688;

struct Setup {
    cloud: PointCloud,
    cam: LidarToCamera,
    file: tempfile::NamedTempFile,
}

fn setup() -> Setup {
    let (ego_from_lidar, ego_from_cam) = (calibration::ego_from_lidar_top(), calibration::ego_from_cam_front());
    let world = SceneWorld::generate(0, 0, 21.0);
    let (t_lidar, t_cam) = (5.0, 5.0 - 0.035);
    let global_from_ego_at_lidar = world.ego_pose(t_lidar);
    // Sky rays return nothing: cast more and keep the size of a real sweep.
    let (mut pts, _) = lidar_sweep(&world, t_lidar, &(global_from_ego_at_lidar * ego_from_lidar), 1400);
    assert!(pts.len() >= 5 * REAL_SWEEP_POINTS, "sweep too small: {}", pts.len() / 5);
    pts.truncate(5 * REAL_SWEEP_POINTS);
    let file = tempfile::NamedTempFile::new().unwrap();
    write_points(file.path(), &pts).unwrap();
    let chain = NuScenesChain {
        ego_from_lidar,
        global_from_ego_at_lidar,
        global_from_ego_at_cam: world.ego_pose(t_cam),
        ego_from_cam,
    };
    let cam = LidarToCamera::nuscenes(&chain, calibration::cam_front_intrinsic(1600, 900), 1600, 900).unwrap();
    Setup { cloud: PointCloud { layout: PointLayout::NuScenes, data: pts }, cam, file }
}

fn median_ns(mut f: impl FnMut(), runs: usize) -> f64 {
    let mut t: Vec<f64> = (0..runs)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_nanos() as f64
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[runs / 2]
}

fn bench(c: &mut Criterion) {
    let s = setup();
    let opts = DepthOptions::default();
    let mut g = c.benchmark_group("projector");
    let mut zeros = DepthMap::new(1600, 900);
    g.bench_function("zero_1600x900_f32", |b| b.iter(|| std::hint::black_box(&mut zeros.data).fill(0.0)));
    let mut proj = DepthProjector::new();
    g.bench_function("depth_map_34688_points_reused_buffer", |b| {
        b.iter(|| {
            std::hint::black_box(proj.project(&s.cloud, &s.cam, &opts));
        })
    });
    g.bench_function("depth_map_34688_points_fresh_map", |b| b.iter(|| depth_map(&s.cloud, &s.cam, &opts)));
    g.bench_function("mmap_pcd_bin_and_depth_map", |b| {
        b.iter(|| {
            let cloud = map_points(s.file.path(), PointLayout::NuScenes).unwrap();
            std::hint::black_box(proj.project(&cloud, &s.cam, &opts));
        })
    });
    g.bench_function("read_pcd_bin_and_depth_map", |b| {
        b.iter(|| {
            let cloud = read_points(s.file.path(), PointLayout::NuScenes).unwrap();
            std::hint::black_box(proj.project(&cloud, &s.cam, &opts));
        })
    });
    g.finish();

    // The ratio the target is stated in, measured in this same run.
    let zero = median_ns(|| std::hint::black_box(&mut zeros.data).fill(0.0), 301);
    let project = median_ns(
        || {
            std::hint::black_box(proj.project(&s.cloud, &s.cam, &opts));
        },
        301,
    );
    let fresh = median_ns(
        || {
            std::hint::black_box(depth_map(&s.cloud, &s.cam, &opts));
        },
        301,
    );
    eprintln!(
        "\nmedian of 301: zero 1600x900 {:.1} us, depth map (reused buffer) {:.1} us = {:.2}x zeroing, fresh map {:.1} us = {:.2}x zeroing; {} of {} points in view",
        zero / 1e3,
        project / 1e3,
        project / zero,
        fresh / 1e3,
        fresh / zero,
        proj.project(&s.cloud, &s.cam, &opts).filled(),
        REAL_SWEEP_POINTS
    );
}

criterion_group!(benches, bench);
criterion_main!(benches);
