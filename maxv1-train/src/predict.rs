//! Batched inference: waypoints by next waypoint prediction (10 cached decode steps), or the
//! text baseline's greedy answer parsed by maxv1-eval (failures kept and classified, never
//! replaced by zeros). Samples are predicted in parallel; the output keeps the index order.

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use maxv1_data::index::IndexRecord;
use maxv1_data::prompt::{Description, PromptBuilder};
use maxv1_eval::l2::Prediction;
use maxv1_eval::predictions::PredictionRecord;
use maxv1_model::hub::{HubEnv, ModelSource};
use maxv1_model::planner::{HEAD_FILE, MaxV1, Mode, NUM_WAYPOINTS, Processor};
use rayon::prelude::*;
use serde::Serialize;

use crate::checkpoint::resolve;
use crate::error::{Result, TrainError};
use crate::examples::{DepthSource, ExampleSource};

/// Longest text answer: 10 waypoints in the prompt's format take ~60-110 tokens with Qwen's
/// tokenizer; a longer answer is cut and fails to parse (counted as such).
pub const MAX_TEXT_TOKENS: usize = 160;

/// Predictions and what producing them cost.
#[derive(Debug, Clone, Serialize)]
pub struct Predicted {
    /// One record per requested sample, in order.
    pub records: Vec<PredictionRecord>,
    /// Tokens decoded per trajectory (10 in regression mode).
    pub tokens_per_trajectory: f64,
}

/// Predicts samples `indices` of `source` with `model` (a model without autodiff: inference
/// builds no graph). `progress` is called with the number done after each chunk of `batch`.
pub fn predict(
    model: &MaxV1,
    processor: &Processor,
    source: &ExampleSource,
    indices: &[usize],
    batch: usize,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Predicted> {
    let mut records = Vec::with_capacity(indices.len());
    let mut tokens = 0usize;
    for chunk in indices.chunks(batch.max(1)) {
        let out: Vec<(PredictionRecord, usize)> = chunk
            .par_iter()
            .map(|&i| -> Result<(PredictionRecord, usize)> {
                let ex = source.load(processor, i, false)?;
                Ok(match processor.settings.mode {
                    Mode::Regression => {
                        let w = model.decode_waypoints(&ex.sample)?;
                        let p = Prediction { points: w.map(|[x, y]| [x as f64, y as f64]) };
                        (PredictionRecord::new(ex.token, &p), NUM_WAYPOINTS)
                    }
                    Mode::Text => {
                        let ids = model.generate_text(&ex.sample, MAX_TEXT_TOKENS, &[processor.im_end_id])?;
                        let text = processor.tokenizer.tokenizer.decode(&ids, true).map_err(|e| {
                            maxv1_model::ModelError::Tokenizer(format!("decoding the answer of {}: {e}", ex.token))
                        })?;
                        (PredictionRecord::from_text(ex.token, &text), ids.len() + 1)
                    }
                })
            })
            .collect::<Result<_>>()?;
        for (r, n) in out {
            records.push(r);
            tokens += n;
        }
        progress(records.len());
    }
    let tokens_per_trajectory = if records.is_empty() { 0.0 } else { tokens as f64 / records.len() as f64 };
    Ok(Predicted { records, tokens_per_trajectory })
}

/// A trained model opened for inference, with the processor it was trained with.
pub struct Trained {
    /// The model.
    pub model: MaxV1,
    /// Its processor (mode, RGB-D, image budget, prompt template).
    pub processor: Processor,
    /// The checkpoint folder it came from.
    pub dir: PathBuf,
}

impl Trained {
    /// Opens a trained model: a run folder of [`crate::trainer::train`] (its newest
    /// checkpoint), a checkpoint, `best/`, or a hub id of such a checkpoint (found in the
    /// HuggingFace cache, downloaded there when missing and `HF_HUB_OFFLINE` is unset).
    pub fn open(source: &ModelSource, device: &Device) -> Result<Trained> {
        let folder = HubEnv::from_env().resolve(source)?.ok_or(TrainError::TinyIsNotAModel)?;
        let dir = resolve(&folder)?;
        let processor = Processor::from_dir(&dir, Mode::Regression, false)?;
        if processor.settings.mode == Mode::Regression && !dir.join(HEAD_FILE).is_file() {
            return Err(TrainError::NotAPlanner { dir, file: HEAD_FILE });
        }
        let model = MaxV1::load(&dir, &processor, 0, device)?;
        Ok(Trained { model, processor, dir })
    }

    /// Predicts every record of an index whose images are under `dataroot`, `batch` samples at a
    /// time (each on its own thread), with the prompt's description as the model was trained;
    /// RGB-D models read their depth from the dataroot's tables.
    pub fn predict_index(
        &self,
        records: Vec<IndexRecord>,
        dataroot: &Path,
        batch: usize,
        description: Description,
        progress: &(dyn Fn(usize) + Sync),
    ) -> Result<Predicted> {
        let depth = if self.processor.settings.fusion { Some(DepthSource::nuscenes(dataroot, None)?) } else { None };
        let n = records.len();
        let prompts = PromptBuilder { description };
        let source = ExampleSource { records, dataroot: dataroot.to_path_buf(), prompts, depth };
        let idx: Vec<usize> = (0..n).collect();
        predict(&self.model, &self.processor, &source, &idx, batch, progress)
    }
}

/// `n` evenly spaced indices out of `len` (all when `n >= len`): a validation subset that
/// covers every scene instead of the first few.
pub fn spread(len: usize, n: Option<usize>) -> Vec<usize> {
    match n {
        Some(n) if n < len => (0..n).map(|k| k * len / n).collect(),
        _ => (0..len).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_covers_the_range() {
        assert_eq!(spread(10, Some(3)), vec![0, 3, 6]);
        assert_eq!(spread(4, Some(9)), vec![0, 1, 2, 3]);
        assert_eq!(spread(5, None).len(), 5);
    }
}
