//! The sample index: one record per keyframe sample with its ground-truth waypoints, written as
//! JSON Lines by `maxv1 prepare` and read back by training and evaluation.

use std::path::Path;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::instructions::Instructions;
use crate::nuscenes::{NuScenes, SceneSamples};
use crate::pointcloud::{PointLayout, check_len};
use crate::splits::Split;
use crate::waypoints::{
    CategoryThresholds, HeadingCategory, NUM_WAYPOINTS, TrajectoryFrame, category_of, future_waypoints, future_yaws,
};

/// One line of `index.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IndexRecord {
    /// The dataset (`nuscenes`, `vod`, `robotcar` in the file).
    pub dataset: crate::Dataset,
    /// Sample token (or frame id for datasets without tokens).
    pub sample_token: String,
    /// Scene name.
    pub scene: String,
    /// Unix microseconds.
    pub timestamp: i64,
    /// Front image, relative to the dataroot.
    pub image: String,
    /// Lidar sweep, relative to the dataroot.
    pub lidar: String,
    /// Ten future positions (m), in the frame the index was built in (ego by default).
    pub waypoints: [[f64; 2]; NUM_WAYPOINTS],
    /// Which steps exist.
    pub valid: [bool; NUM_WAYPOINTS],
    /// Heading category (always from the ego-frame trajectory).
    pub category: HeadingCategory,
    /// Scene description.
    pub description: String,
    /// doScenes instruction, or `""`.
    pub instruction: String,
    /// Frame of `waypoints` (`ego` unless built with `--frame lidar`); older indexes without the
    /// field are ego-frame.
    #[serde(default)]
    pub frame: TrajectoryFrame,
}

impl IndexRecord {
    /// Whether any future step is valid. Training leaves the others out (a scene's last
    /// keyframe): their loss is 0 whatever the model predicts.
    pub fn has_future(&self) -> bool {
        self.valid.iter().any(|&v| v)
    }

    /// The ground-truth trajectory of this record.
    pub fn trajectory(&self) -> crate::waypoints::Trajectory {
        crate::waypoints::Trajectory { points: self.waypoints, valid: self.valid }
    }

    /// The front image as the model sees it: `dataroot/image` decoded (JPEG as Pillow decodes it,
    /// [`crate::camera_image`]), and for RobotCar (raw
    /// GBRG Bayer frames) demosaiced and cropped to 16:9 as Max-V1 does
    /// ([`crate::robotcar::load_image`]). Training, evaluation and the pictures all read images
    /// through here.
    pub fn load_image(&self, dataroot: &Path) -> Result<image::RgbImage> {
        let path = dataroot.join(&self.image);
        if self.dataset == crate::Dataset::Robotcar {
            return crate::robotcar::load_image(&path, &crate::robotcar::Crop::default());
        }
        crate::camera_image::read_rgb(&path)
    }
}

/// How to build the index.
#[derive(Debug, Clone)]
pub struct IndexOptions {
    /// Which scenes.
    pub split: Split,
    /// Frame of the written waypoints.
    pub frame: TrajectoryFrame,
    /// Category thresholds.
    pub thresholds: CategoryThresholds,
    /// Check that every image decodes its header and every lidar file has a valid length.
    pub check_files: bool,
    /// doScenes instructions joined on scene name.
    pub instructions: Option<Instructions>,
}

impl Default for IndexOptions {
    fn default() -> Self {
        IndexOptions {
            split: Split::All,
            frame: TrajectoryFrame::Ego,
            thresholds: CategoryThresholds::default(),
            check_files: true,
            instructions: None,
        }
    }
}

fn check_files(root: &Path, scene: &SceneSamples) -> Result<()> {
    for s in &scene.samples {
        let img = root.join(&s.cam_front.filename);
        if !img.is_file() {
            return Err(DataError::MissingFile {
                path: img,
                table: "sample_data",
                token: s.cam_front.sample_data_token.to_string(),
            });
        }
        image::image_dimensions(&img).map_err(|e| DataError::BadImage { path: img.clone(), message: e.to_string() })?;
        let pcd = root.join(&s.lidar_top.filename);
        if !pcd.is_file() {
            return Err(DataError::MissingFile {
                path: pcd,
                table: "sample_data",
                token: s.lidar_top.sample_data_token.to_string(),
            });
        }
        check_len(&pcd, PointLayout::NuScenes)?;
    }
    Ok(())
}

/// The index records of one resolved scene.
pub fn scene_records(scene: &SceneSamples, opts: &IndexOptions) -> Vec<IndexRecord> {
    let instruction = opts.instructions.as_ref().map_or("", |i| i.get(&scene.name));
    let poses: Vec<_> = scene.samples.iter().map(|s| s.lidar_top.global_from_ego).collect();
    scene
        .samples
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let future = &poses[i + 1..];
            let ego = future_waypoints(&poses[i], future, TrajectoryFrame::Ego, &s.lidar_top.ego_from_sensor);
            let written = match opts.frame {
                TrajectoryFrame::Ego => ego,
                f => future_waypoints(&poses[i], future, f, &s.lidar_top.ego_from_sensor),
            };
            IndexRecord {
                dataset: crate::Dataset::Nuscenes,
                sample_token: s.token.to_string(),
                scene: scene.name.clone(),
                timestamp: s.timestamp,
                image: s.cam_front.filename.clone(),
                lidar: s.lidar_top.filename.clone(),
                waypoints: written.points,
                valid: written.valid,
                category: category_of(&ego, &future_yaws(&poses[i], future), &opts.thresholds),
                // The paper gives every test-split scene its placeholder (the test tables hold
                // no descriptions), whatever split the index is built for.
                description: if Split::Test.contains(&scene.name) {
                    crate::prompt::TEST_PLACEHOLDER.to_string()
                } else {
                    scene.description.clone()
                },
                instruction: instruction.to_string(),
                frame: opts.frame,
            }
        })
        .collect()
}

/// Builds the index of a loaded version, scenes in table order, in parallel;
/// `progress(done_scenes)` is called as scenes finish.
pub fn build_index(db: &NuScenes, opts: &IndexOptions, progress: &(dyn Fn(usize) + Sync)) -> Result<Vec<IndexRecord>> {
    let scenes: Vec<usize> = (0..db.scene.len()).filter(|&i| opts.split.contains(&db.scene.rows()[i].name)).collect();
    if scenes.is_empty() {
        return Err(DataError::EmptySplit {
            split: opts.split.to_string(),
            version: db.version.clone(),
            present: db.scene.len(),
        });
    }
    let _span =
        tracing::info_span!("indexing", version = %db.version, split = %opts.split, scenes = scenes.len()).entered();
    let keyframes = db.keyframe_lookup()?;
    let done = std::sync::atomic::AtomicUsize::new(0);
    let per_scene: Vec<Vec<IndexRecord>> = scenes
        .par_iter()
        .map(|&i| {
            let scene = db.scene_samples(i, &keyframes)?;
            if opts.check_files {
                check_files(&db.dataroot, &scene)?;
            }
            progress(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1);
            Ok(scene_records(&scene, opts))
        })
        .collect::<Result<_>>()?;
    let records: Vec<IndexRecord> = per_scene.into_iter().flatten().collect();
    tracing::info!(records = records.len(), "indexed");
    Ok(records)
}

/// Writes records as JSON Lines, atomically (temporary file, then rename).
pub fn write_index(path: &Path, records: &[IndexRecord]) -> Result<()> {
    crate::jsonl::write_atomic(path, records)
}

/// Reads `index.jsonl`; a bad line is reported with its line number.
/// Every record's `image` and `lidar` must stay inside the dataroot they are relative to
/// ([`crate::durable::stays_inside`]): an index is data, not a licence to open any file.
pub fn read_index(path: &Path) -> Result<Vec<IndexRecord>> {
    let rows: Vec<(usize, IndexRecord)> = crate::jsonl::read(path)?;
    for (line, r) in &rows {
        for (field, value) in [("image", &r.image), ("lidar", &r.lidar)] {
            if !value.is_empty() && !crate::durable::stays_inside(Path::new(value)) {
                return Err(DataError::BadFile {
                    path: path.to_path_buf(),
                    reason: format!(
                        "line {line}: {field} '{value}' leaves the dataroot (absolute, or with '..'); paths in an index are relative to it"
                    ),
                });
            }
        }
    }
    Ok(rows.into_iter().map(|(_, r)| r).collect())
}

/// Samples per heading category, in [`HeadingCategory::ALL`] order.
pub fn category_counts(records: &[IndexRecord]) -> [usize; 4] {
    let mut c = [0; 4];
    for r in records {
        c[r.category as usize] += 1;
    }
    c
}
