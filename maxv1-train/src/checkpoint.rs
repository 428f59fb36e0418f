//! Training checkpoints. A checkpoint folder is a complete model folder (the backbone in the HF
//! layout, the head, tokenizer, configs; loadable by `maxv1 predict` and by transformers) plus
//! what resuming needs: the AdamW moments (`optimizer.bpk`, Burn's burnpack record, keyed by
//! the parameters' stable ids) and `state.json` (step, epoch, best validation). Data order and
//! scheduled-sampling draws are pure functions of the seed and the step, so nothing else is
//! needed to continue exactly.
//!
//! Every write goes to a temporary folder that is flushed to the disk (every file and folder
//! `fsync`ed), then renamed into place; `latest` (a one-line file naming the newest checkpoint)
//! is replaced durably after it, and only then are older checkpoints pruned. A crash or a power
//! loss at any point leaves `latest` naming a complete checkpoint.

use std::path::{Path, PathBuf};

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::ModuleOptimizer;
use burn::tensor::Tensor;
use maxv1_data::durable;
use maxv1_model::export::{SaveDtype, save_safetensors};
use maxv1_model::hub::ModelSource;
use maxv1_model::planner::{MaxV1, Processor};
use serde::{Deserialize, Serialize};

use crate::config::TrainConfig;
use crate::error::{Result, TrainError};

/// With `model = "tiny"`, the folder of the run that holds the random initial checkpoint.
pub const TINY_INIT_DIR: &str = "tiny-init";
/// The file in a run folder that names its newest checkpoint.
pub const LATEST: &str = "latest";
/// Optimizer state inside a checkpoint.
pub const OPTIMIZER_FILE: &str = "optimizer.bpk";
/// Loop state inside a checkpoint.
pub const STATE_FILE: &str = "state.json";

/// Where the loop stands.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Optimizer steps done.
    pub step: usize,
    /// Samples consumed.
    pub samples_seen: usize,
    /// Best validation L2 (L2_avg, mean of 1/2/3 s) so far.
    pub best_val: Option<f64>,
    /// Step of the best validation.
    pub best_step: Option<usize>,
}

fn ckpt_err(path: &Path, reason: impl std::fmt::Display) -> TrainError {
    TrainError::Checkpoint { path: path.to_path_buf(), reason: reason.to_string() }
}

/// Writes `model` (its weights in the run's `save_dtype`; under LoRA the factors too, in our
/// layout and PEFT's; + optimizer and state when given) to `dir`, replacing it atomically.
pub fn save_to(
    dir: &Path,
    model: &MaxV1,
    processor: &Processor,
    optim: Option<&ModuleOptimizer>,
    state: &TrainState,
    run: &TrainConfig,
) -> Result<()> {
    let name = dir.file_name().and_then(|n| n.to_str()).unwrap_or("checkpoint");
    let parent = dir.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| TrainError::io(parent, e))?;
    let tmp = parent.join(format!(".{name}.tmp"));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| TrainError::io(&tmp, e))?;
    }
    model.save(processor, &tmp, run.save_dtype)?;
    // Under LoRA the folder also keeps the factors themselves, so a resumed run continues them,
    // and PEFT's adapter for PyTorch users.
    let factors = crate::lora::adapters(model);
    if let (false, Some(lora)) = (factors.is_empty(), &run.lora) {
        save_safetensors(&tmp.join(crate::lora::ADAPTER_FILE), &factors, SaveDtype::F32)?;
        // PEFT loads the base by this name: the hub id or folder, or the tiny model's folder.
        let base = match run.model_source()? {
            ModelSource::Tiny => run.out.join(TINY_INIT_DIR).display().to_string(),
            other => other.to_string(),
        };
        crate::lora::export_peft(model, lora, &base, &tmp.join(crate::lora::PEFT_DIR))?;
    }
    if let Some(o) = optim {
        o.save(tmp.join(OPTIMIZER_FILE)).map_err(|e| ckpt_err(&tmp, format!("optimizer state: {e:?}")))?;
    }
    let st = tmp.join(STATE_FILE);
    std::fs::write(&st, serde_json::to_string_pretty(state).expect("json")).map_err(|e| TrainError::io(&st, e))?;
    // On the disk before it takes the checkpoint's name: a rename can reach the disk before the
    // data it names.
    durable::sync_tree(&tmp).map_err(|e| TrainError::io(&tmp, e))?;
    // Replace: move the old folder aside first, so a crash leaves one complete copy.
    let old = parent.join(format!(".{name}.old"));
    if dir.exists() {
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(|e| TrainError::io(&old, e))?;
        }
        std::fs::rename(dir, &old).map_err(|e| TrainError::io(dir, e))?;
    }
    std::fs::rename(&tmp, dir).map_err(|e| TrainError::io(dir, e))?;
    durable::sync_dir(parent).map_err(|e| TrainError::io(parent, e))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(|e| TrainError::io(&old, e))?;
    }
    Ok(())
}

/// Rewrites `state.json` of the checkpoint `dir` (after the validation of its step).
pub fn update_state(dir: &Path, state: &TrainState) -> Result<()> {
    let p = dir.join(STATE_FILE);
    durable::write(&p, serde_json::to_string_pretty(state).expect("json").as_bytes()).map_err(|e| TrainError::io(&p, e))
}

/// The module path of the first parameter of `model` holding a NaN or an infinity.
pub fn first_non_finite(model: &MaxV1) -> Option<String> {
    struct Finite {
        path: maxv1_model::keys::ModulePath,
        found: Option<String>,
    }
    impl ModuleVisitor for Finite {
        fn enter_module(&mut self, name: &str, container: &str) {
            self.path.enter(name, container);
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.exit();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if self.found.is_none() && !param.val().is_finite().all().into_scalar::<bool>() {
                self.found = Some(self.path.joined());
            }
        }
    }
    let mut v = Finite { path: Default::default(), found: None };
    model.visit(&mut v);
    v.found
}

/// Writes the checkpoint of step `state.step` under `run/checkpoints/` and points `latest` at
/// it; keeps the newest `keep_checkpoints` step checkpoints.
pub fn save_step(
    model: &MaxV1,
    processor: &Processor,
    optim: &ModuleOptimizer,
    state: &TrainState,
    run: &TrainConfig,
) -> Result<PathBuf> {
    let rel = format!("checkpoints/step-{:07}", state.step);
    let dir = run.out.join(&rel);
    save_to(&dir, model, processor, Some(optim), state, run)?;
    let latest = run.out.join(LATEST);
    durable::write(&latest, format!("{rel}\n").as_bytes()).map_err(|e| TrainError::io(&latest, e))?;
    // Only now that `latest` names the new checkpoint on the disk may older ones go.
    prune(&run.out.join("checkpoints"), run.keep_checkpoints.max(1))?;
    Ok(dir)
}

fn prune(dir: &Path, keep: usize) -> Result<()> {
    let mut steps: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| TrainError::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("step-")))
        .collect();
    steps.sort();
    let n = steps.len().saturating_sub(keep);
    for p in &steps[..n] {
        std::fs::remove_dir_all(p).map_err(|e| TrainError::io(p, e))?;
    }
    Ok(())
}

/// The checkpoint a path means: a run folder (its `latest`), or a model folder itself.
pub fn resolve(path: &Path) -> Result<PathBuf> {
    let latest = path.join(LATEST);
    if latest.is_file() {
        let rel = std::fs::read_to_string(&latest).map_err(|e| TrainError::io(&latest, e))?;
        if !durable::stays_inside(Path::new(rel.trim())) {
            return Err(ckpt_err(&latest, format!("names '{}', which is not a folder inside the run", rel.trim())));
        }
        let dir = path.join(rel.trim());
        if !dir.join("model.safetensors").is_file() && !dir.join("model.safetensors.index.json").is_file() {
            return Err(ckpt_err(&dir, format!("named by {} but holds no model", latest.display())));
        }
        return Ok(dir);
    }
    if path.join("model.safetensors").is_file() || path.join("model.safetensors.index.json").is_file() {
        return Ok(path.to_path_buf());
    }
    Err(ckpt_err(path, "neither a run folder (no 'latest') nor a model folder (no model.safetensors)"))
}

/// Reads `state.json` of a checkpoint.
pub fn read_state(dir: &Path) -> Result<TrainState> {
    let p = dir.join(STATE_FILE);
    let text = std::fs::read_to_string(&p).map_err(|e| TrainError::io(&p, e))?;
    serde_json::from_str(&text).map_err(|e| ckpt_err(&p, e))
}
