//! LoRA fine-tuning with Burn's built-in adapters (`Module::apply_lora`): the chosen projection
//! weights `W` ([in, out]) become `W + alpha / rank * A B` with `A` [in, rank] and `B` [rank, out]
//! trainable and `W` frozen; every other backbone tensor is frozen too, the waypoint head stays
//! fully trainable (it starts from scratch).
//!
//! Two things Burn leaves to us, because training must resume exactly: the factors get
//! [`ParamId`]s hashed from their module path (AdamW's moments are keyed by ids), and `A` is
//! drawn from the run's seed (Burn draws it from the backend's unseeded generator). A checkpoint
//! holds the merged model in the HF layout (what `maxv1 predict` and transformers load) and the
//! factors in [`ADAPTER_FILE`]; resuming re-applies the adapters to the base model and restores
//! the factors from that file.

use std::collections::BTreeMap;
use std::path::Path;

use burn::module::{Lora, Module, ModuleMapper, ModuleVisitor, Param, ParamGroup, ParamId};
use burn::tensor::{Tensor, TensorData};
use maxv1_model::export::{NamedTensor, SaveDtype, normal};
use maxv1_model::keys::ModulePath;
use maxv1_model::planner::MaxV1;
use maxv1_model::weights::Weights;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// The adapter factors of a LoRA checkpoint.
pub const ADAPTER_FILE: &str = "lora_adapters.safetensors";
/// The folder of a LoRA checkpoint that holds the adapter in PEFT's layout
/// (`PeftModel.from_pretrained(base, "<checkpoint>/peft")`). A folder of its own: transformers
/// takes a model folder with an `adapter_config.json` for an adapter, and the checkpoint's own
/// weights are the merged model.
pub const PEFT_DIR: &str = "peft";

/// The language model's projections: attention and MLP (the usual LLM LoRA targets).
const LLM_PROJECTIONS: [&str; 7] = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"];
/// The vision tower's projections.
const VIT_PROJECTIONS: [&str; 5] = ["qkv", "proj", "gate_proj", "up_proj", "down_proj"];

/// `[lora]` of the training configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoraConfig {
    /// Rank of the factors.
    pub rank: usize,
    /// Scale numerator: the update is `alpha / rank * A B`.
    pub alpha: f64,
    /// The language model's projections that get adapters (names of
    /// `model.layers.N.{self_attn,mlp}.*`).
    pub targets: Vec<String>,
    /// Also adapt the vision tower's projections (`qkv`, `proj`, `gate_proj`, `up_proj`,
    /// `down_proj`); off: the vision tower is frozen.
    pub vision: bool,
}

impl Default for LoraConfig {
    fn default() -> Self {
        LoraConfig { rank: 16, alpha: 32.0, targets: LLM_PROJECTIONS.map(String::from).to_vec(), vision: false }
    }
}

impl LoraConfig {
    /// Checks rank and targets.
    pub fn validate(&self) -> Result<()> {
        let bad = |reason: String| Err(TrainError::Config { path: None, reason });
        if self.rank == 0 || !(self.alpha.is_finite() && self.alpha > 0.0) {
            return bad("lora.rank must be at least 1 and lora.alpha positive".into());
        }
        if self.targets.is_empty() && !self.vision {
            return bad("lora.targets is empty and lora.vision is off: nothing to adapt".into());
        }
        if let Some(t) = self.targets.iter().find(|t| !LLM_PROJECTIONS.contains(&t.as_str())) {
            return bad(format!("lora.targets: unknown projection '{t}' (one of {})", LLM_PROJECTIONS.join(", ")));
        }
        Ok(())
    }

    /// The module paths that get adapters: transformers' module names below [`MaxV1`]'s `vlm`
    /// (`vlm.model.language_model.layers.3.self_attn.q_proj.weight`).
    fn patterns(&self) -> Vec<String> {
        let mut p = Vec::new();
        if !self.targets.is_empty() {
            p.push(format!(
                r"^{VLM}model\.language_model\.layers\.\d+\.(self_attn|mlp)\.({})\.weight$",
                self.targets.join("|")
            ));
        }
        if self.vision {
            p.push(format!(r"^{VLM}model\.visual\.blocks\.\d+\.(attn|mlp)\.({})\.weight$", VIT_PROJECTIONS.join("|")));
        }
        p
    }
}

/// The prefix of the backbone's paths in [`MaxV1`], as a regular expression.
const VLM: &str = r"vlm\.";

/// Replaces every factor's id by a hash of its key and, where `values` has the key, its value
/// (else `A` is drawn from `seed`, as LoRA's usual N(0, 1 / rank), and `B` is kept at zero).
struct Factors<'a> {
    path: ModulePath,
    values: Option<&'a BTreeMap<String, NamedTensor>>,
    rank: usize,
    seed: u64,
    seen: Vec<String>,
    missing: Vec<String>,
}

impl ModuleMapper for Factors<'_> {
    fn enter_module(&mut self, name: &str, container: &str) {
        self.path.enter(name, container);
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.exit();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let Some(key) = self.path.factor_key() else { return param };
        let (_, tensor, mapper) = param.consume();
        let (shape, device, dtype, grad) = (tensor.shape(), tensor.device(), tensor.dtype(), tensor.is_require_grad());
        let values: Option<Vec<f32>> = match self.values {
            Some(v) => match v.get(&key) {
                Some(t) if t.shape[..] == tensor.dims()[..] => Some(t.data.clone()),
                _ => {
                    self.missing.push(key.clone());
                    None
                }
            },
            None if key.ends_with("lora_a") => {
                let mut rng =
                    rand_chacha::ChaCha8Rng::seed_from_u64(self.seed ^ maxv1_model::weights::stable_hash(&key));
                Some(normal(&mut rng, shape.num_elements(), 1.0 / self.rank as f32))
            }
            None => None,
        };
        let tensor = match values {
            Some(v) => Tensor::<D>::from_data(TensorData::new(v, shape), &device).cast(dtype).set_require_grad(grad),
            None => tensor,
        };
        self.seen.push(key.clone());
        Param::from_mapped_value(ParamId::from(maxv1_model::weights::stable_hash(&key)), tensor, mapper)
    }
}

/// Attaches adapters to `model` as `cfg` says; the base is frozen, the head stays trainable.
pub fn attach(model: MaxV1, cfg: &LoraConfig, seed: u64) -> Result<MaxV1> {
    cfg.validate()?;
    let group = ParamGroup::from_any_regexes(cfg.patterns())
        .map_err(|e| TrainError::Config { path: None, reason: format!("lora targets: {e:?}") })?;
    let mut model = model.apply_lora(Lora::new(cfg.rank, cfg.alpha).set_param_group(group));
    model.waypoint_head = model.waypoint_head.unfreeze();
    let mut f =
        Factors { path: ModulePath::default(), values: None, rank: cfg.rank, seed, seen: vec![], missing: vec![] };
    let model = model.map(&mut f);
    if f.seen.is_empty() {
        return Err(TrainError::Config { path: None, reason: "lora: no parameter matched the targets".into() });
    }
    Ok(model)
}

/// Restores the factors a checkpoint saved in [`ADAPTER_FILE`] into a model that [`attach`] prepared the same
/// way. Every factor must be in the file with its shape, and the file must hold nothing else.
pub fn restore(model: MaxV1, path: &Path) -> Result<MaxV1> {
    let bad = |reason: String| TrainError::Checkpoint { path: path.to_path_buf(), reason };
    let mut w = Weights::open_file(path)?;
    let mut values = BTreeMap::new();
    for key in w.unused("") {
        let (shape, data) = w.take_values(&key)?;
        values.insert(key.clone(), NamedTensor { key, shape, data });
    }
    let mut f =
        Factors { path: ModulePath::default(), values: Some(&values), rank: 1, seed: 0, seen: vec![], missing: vec![] };
    let model = model.map(&mut f);
    if let Some(k) = f.missing.first() {
        return Err(bad(format!(
            "no adapter '{k}' with the model's shape ({} of {} missing)",
            f.missing.len(),
            f.seen.len()
        )));
    }
    if let Some(k) = values.keys().find(|k| !f.seen.contains(k)) {
        return Err(bad(format!("adapter '{k}' matches no adapted weight of the model")));
    }
    Ok(model)
}

/// Collects the factors by key.
#[derive(Default)]
struct Collect {
    path: ModulePath,
    out: Vec<NamedTensor>,
}

impl ModuleVisitor for Collect {
    fn enter_module(&mut self, name: &str, container: &str) {
        self.path.enter(name, container);
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.exit();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(key) = self.path.factor_key() {
            let t = param.val();
            let shape = t.dims().to_vec();
            let data = t.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 data");
            self.out.push(NamedTensor { key, shape, data });
        }
    }
}

/// The factors of `model` (empty without LoRA).
pub fn adapters(model: &MaxV1) -> Vec<NamedTensor> {
    let mut c = Collect::default();
    model.visit(&mut c);
    c.out
}

/// transformers' module name (`Qwen2_5_VLForConditionalGeneration.named_modules()` @ 5.27.1)
/// of an adapted weight: its path without `vlm.` and `.weight`, as the backbone's fields nest as
/// transformers' modules.
fn hf_module(weight_path: &str) -> Option<&str> {
    weight_path.strip_prefix("vlm.")?.strip_suffix(".weight")
}

impl LoraConfig {
    /// PEFT's `target_modules` for these targets: one regular expression that PEFT matches in
    /// full against transformers' module names.
    fn peft_target_modules(&self) -> String {
        let mut alternatives = Vec::new();
        if !self.targets.is_empty() {
            let (attn, mlp): (Vec<&str>, Vec<&str>) = self
                .targets
                .iter()
                .map(String::as_str)
                .partition(|t| !matches!(*t, "gate_proj" | "up_proj" | "down_proj"));
            let mut subs = Vec::new();
            if !attn.is_empty() {
                subs.push(format!("self_attn\\.({})", attn.join("|")));
            }
            if !mlp.is_empty() {
                subs.push(format!("mlp\\.({})", mlp.join("|")));
            }
            alternatives.push(format!("model\\.language_model\\.layers\\.\\d+\\.({})", subs.join("|")));
        }
        if self.vision {
            alternatives.push(
                "model\\.visual\\.blocks\\.\\d+\\.(attn\\.(qkv|proj)|mlp\\.(gate_proj|up_proj|down_proj))".to_string(),
            );
        }
        alternatives.join("|")
    }
}

/// Writes the adapters of `model` into `dir` in PEFT's layout: `adapter_config.json` and
/// `adapter_model.safetensors` with PEFT's keys
/// (`base_model.model.<module>.lora_A.weight`) and orientation (`lora_A` `[rank, in]`,
/// `lora_B` `[out, rank]`: transposes of Burn's `A` `[in, rank]` and `B` `[rank, out]`, as
/// transformers' weights are of Burn's). `base_model` is what the run fine-tuned.
pub fn export_peft(model: &MaxV1, cfg: &LoraConfig, base_model: &str, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| TrainError::io(dir, e))?;
    let mut tensors = Vec::new();
    for f in adapters(model) {
        let (weight, which) = f.key.rsplit_once(".lora_").expect("factor keys end in .lora_a / .lora_b");
        let module = hf_module(weight).ok_or_else(|| TrainError::Checkpoint {
            path: dir.to_path_buf(),
            reason: format!("adapter on '{weight}', which has no transformers module name"),
        })?;
        let [rows, cols] = f.shape[..] else { unreachable!("LoRA factors are matrices") };
        let mut t = vec![0f32; f.data.len()];
        for r in 0..rows {
            for c in 0..cols {
                t[c * rows + r] = f.data[r * cols + c];
            }
        }
        let peft_name = if which == "a" { "lora_A" } else { "lora_B" };
        tensors.push(NamedTensor {
            key: format!("base_model.model.{module}.{peft_name}.weight"),
            shape: vec![cols, rows],
            data: t,
        });
    }
    maxv1_model::export::save_safetensors(&dir.join("adapter_model.safetensors"), &tensors, SaveDtype::F32)?;
    let config = serde_json::json!({
        "peft_type": "LORA",
        "task_type": null,
        "base_model_name_or_path": base_model,
        "r": cfg.rank,
        "lora_alpha": cfg.alpha,
        "lora_dropout": 0.0,
        "target_modules": cfg.peft_target_modules(),
        "bias": "none",
        "fan_in_fan_out": false,
        "use_rslora": false,
        "use_dora": false,
        "init_lora_weights": true,
        "modules_to_save": null,
        "inference_mode": true,
    });
    let p = dir.join("adapter_config.json");
    maxv1_data::durable::write(&p, serde_json::to_string_pretty(&config).expect("json").as_bytes())
        .map_err(|e| TrainError::io(&p, e))
}

/// Trainable parameters (the factors and the head under LoRA).
pub fn trainable_parameters(model: &MaxV1) -> usize {
    struct Count(usize);
    impl ModuleVisitor for Count {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if param.base().is_require_grad() {
                self.0 += param.lazy_shape().num_elements();
            }
        }
    }
    let mut c = Count(0);
    model.visit(&mut c);
    c.0
}
