//! From index records to model inputs, off the training thread: the image decoded and
//! preprocessed (RGB or RGB-D), the prompt built and tokenised, the ground truth as f32. A
//! background thread loads whole batches in parallel (rayon) and keeps a bounded number ready.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, sync_channel};

use maxv1_data::index::IndexRecord;
use maxv1_data::nuscenes::{LoadOptions, NuScenes, resolve_version};
use maxv1_data::pointcloud::{PointLayout, read_points};
use maxv1_data::prompt::PromptBuilder;
use maxv1_data::waypoints::{HeadingCategory, NUM_WAYPOINTS};
use maxv1_eval::text::format_waypoints;
use maxv1_fusion::camera::LidarToCamera;
use maxv1_fusion::depth::{DepthOptions, depth_map};
use maxv1_model::planner::{Answer, Mode, Processor, Sample};
use maxv1_model::preprocess::{preprocess, preprocess_rgbd, resized_size};
use rayon::prelude::*;

use crate::augment::{Draw, View, mirror_category, mirror_image, mirror_rows, mirror_text};
use crate::error::{Result, TrainError};

/// One sample ready for the model.
#[derive(Debug, Clone)]
pub struct Example {
    /// Sample token.
    pub token: String,
    /// Heading category (balanced sampling).
    pub category: HeadingCategory,
    /// Model input (with the answer when loaded for training).
    pub sample: Sample,
    /// Ground-truth waypoints (m).
    pub target: [[f32; 2]; NUM_WAYPOINTS],
    /// Which steps exist.
    pub valid: [bool; NUM_WAYPOINTS],
}

/// Camera projection of every sample's LiDAR sweep, for RGB-D input (nuScenes-format dataroots).
#[derive(Debug)]
pub struct DepthSource {
    cams: HashMap<String, LidarToCamera>,
}

impl DepthSource {
    /// Reads the calibration and ego poses of every keyframe sample of the dataroot.
    pub fn nuscenes(dataroot: &Path, version: Option<&str>) -> Result<DepthSource> {
        let version = resolve_version(dataroot, version)?;
        let db = NuScenes::load(dataroot, &version, LoadOptions { annotations: false })?;
        let mut cams = HashMap::new();
        for (token, s) in db.keyframe_samples(|_| true)? {
            let cam = LidarToCamera::from_sample(&s).map_err(|e| TrainError::Sample {
                token: token.clone(),
                path: dataroot.join(&version),
                reason: e.to_string(),
            })?;
            cams.insert(token, cam);
        }
        Ok(DepthSource { cams })
    }

    /// The LiDAR depth map of `record` at `width x height` (the resized image): the camera
    /// matrix is scaled with the image, so the sparse depth is projected at the size the model
    /// sees and never resampled.
    pub fn depth(&self, record: &IndexRecord, dataroot: &Path, width: u32, height: u32) -> Result<Vec<f32>> {
        let lidar = dataroot.join(&record.lidar);
        let fail =
            |reason: String| TrainError::Sample { token: record.sample_token.clone(), path: lidar.clone(), reason };
        let cam = self.cams.get(&record.sample_token).ok_or_else(|| fail("no calibration for this sample".into()))?;
        let (sx, sy) = (width as f64 / cam.width as f64, height as f64 / cam.height as f64);
        let mut k = cam.k;
        for c in 0..3 {
            k[(0, c)] *= sx;
            k[(1, c)] *= sy;
        }
        let scaled = LidarToCamera { cam_from_lidar: cam.cam_from_lidar, k, width, height };
        let cloud = read_points(&lidar, PointLayout::NuScenes)?;
        Ok(depth_map(&cloud, &scaled, &DepthOptions::default()).data)
    }
}

/// The records of a run and how to turn them into [`Example`]s.
#[derive(Debug)]
pub struct ExampleSource {
    /// The index.
    pub records: Vec<IndexRecord>,
    /// Image paths are relative to this.
    pub dataroot: PathBuf,
    /// Prompt settings.
    pub prompts: PromptBuilder,
    /// LiDAR depth for RGB-D input.
    pub depth: Option<DepthSource>,
}

impl ExampleSource {
    /// Loads record `i`; with `answer`, the assistant's answer of `processor`'s mode is appended
    /// (10 placeholders, or the ground truth as text).
    pub fn load(&self, processor: &Processor, i: usize, answer: bool) -> Result<Example> {
        self.load_view(processor, Draw::recorded(i), answer)
    }

    /// Loads the record of `draw` as its view shows it (see [`crate::augment`]).
    pub fn load_view(&self, processor: &Processor, draw: Draw, answer: bool) -> Result<Example> {
        let r = &self.records[draw.index];
        let mirrored = draw.view == View::Mirrored;
        let path = self.dataroot.join(&r.image);
        let fail = |reason: String| TrainError::Sample { token: r.sample_token.clone(), path: path.clone(), reason };
        let mut image = r.load_image(&self.dataroot).map_err(|e| match e {
            // The path is already in the message.
            maxv1_data::DataError::BadImage { message, .. } => fail(message),
            e => fail(e.to_string()),
        })?;
        if mirrored {
            image = mirror_image(&image);
        }
        let pixels = match &self.depth {
            None => preprocess(&image, &processor.image_processor),
            Some(d) => {
                let (w, h) = resized_size(image.width(), image.height(), &processor.image_processor)?;
                let mut depth = d.depth(r, &self.dataroot, w, h)?;
                if mirrored {
                    mirror_rows(&mut depth, w as usize);
                }
                preprocess_rgbd(&image, &depth, &processor.image_processor)
            }
        }
        .map_err(|e| fail(e.to_string()))?;
        let side = if mirrored { -1.0 } else { 1.0 };
        let waypoints = r.waypoints.map(|[x, y]| [x, side * y]);
        let prompt = if mirrored {
            self.prompts.build(&mirror_text(&r.description), &mirror_text(&r.instruction))
        } else {
            self.prompts.build(&r.description, &r.instruction)
        };
        let text;
        let answer = match (answer, processor.settings.mode) {
            (false, _) => Answer::None,
            (true, Mode::Regression) => Answer::Waypoints,
            (true, Mode::Text) => {
                // The valid waypoints (a scene's end masks the rest): the baseline trains on the
                // samples Max-V1 trains on, and learns to stop where the data stops.
                let n = r.valid.iter().take_while(|&&v| v).count();
                text = format_waypoints(&waypoints[..n]);
                Answer::Text(&text)
            }
        };
        let sample = processor.encode_pixels(pixels, &prompt, answer).map_err(|e| fail(e.to_string()))?;
        Ok(Example {
            token: r.sample_token.clone(),
            category: if mirrored { mirror_category(r.category) } else { r.category },
            sample,
            target: waypoints.map(|[x, y]| [x as f32, y as f32]),
            valid: r.valid,
        })
    }
}

/// One batch as loaded: its examples, in order, and how many of its records could not be
/// loaded and were left out (only when skipping bad samples).
#[derive(Debug)]
pub struct Loaded {
    /// The examples.
    pub examples: Vec<Example>,
    /// Records left out.
    pub skipped: usize,
}

/// Batches loaded ahead of the consumer, in order.
pub struct Prefetch {
    rx: Receiver<Result<Loaded>>,
}

impl Iterator for Prefetch {
    type Item = Result<Loaded>;
    fn next(&mut self) -> Option<Self::Item> {
        self.rx.recv().ok()
    }
}

/// Loads the records `batch`. With `skip`, a record that fails is logged and left out (the batch
/// may end up empty).
fn load_batch(
    source: &ExampleSource,
    processor: &Processor,
    batch: &[Draw],
    answer: bool,
    skip: bool,
) -> Result<Loaded> {
    let loaded: Vec<Result<Example>> = batch.par_iter().map(|&d| source.load_view(processor, d, answer)).collect();
    if !skip {
        return Ok(Loaded { examples: loaded.into_iter().collect::<Result<_>>()?, skipped: 0 });
    }
    let (mut examples, mut skipped) = (Vec::with_capacity(batch.len()), 0);
    for r in loaded {
        match r {
            Ok(ex) => examples.push(ex),
            Err(e) => {
                tracing::warn!("skipping a training sample: {e}");
                skipped += 1;
            }
        }
    }
    Ok(Loaded { examples, skipped })
}

/// Starts a thread that loads `batches` (draws of records) with up to `ahead` batches waiting.
/// Each batch's samples are loaded in parallel; the order of batches and samples is kept, so
/// the stream is the same whatever the thread timing. With `skip`, records that cannot be
/// loaded are left out of their batch (see [`Loaded`]). Dropping the iterator stops the thread.
pub fn prefetch(
    source: Arc<ExampleSource>,
    processor: Arc<Processor>,
    batches: Vec<Vec<Draw>>,
    answer: bool,
    ahead: usize,
    skip: bool,
) -> Prefetch {
    let (tx, rx) = sync_channel(ahead.max(1));
    std::thread::spawn(move || {
        for b in batches {
            let loaded = load_batch(&source, &processor, &b, answer, skip);
            let failed = loaded.is_err();
            if tx.send(loaded).is_err() || failed {
                return;
            }
        }
    });
    Prefetch { rx }
}
