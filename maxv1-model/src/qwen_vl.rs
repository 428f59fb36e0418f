//! The Qwen2.5-VL module tree (transformers `modeling_qwen2_5_vl.py` @ 5.27.1,
//! `Qwen2_5_VLForConditionalGeneration`): `model.visual` (the vision tower),
//! `model.language_model` (the decoder) and `lm_head`, each field named and nested as
//! transformers' module, so a parameter's path is its checkpoint key (see [`crate::keys`]).
//! The inspector's [`crate::backbone::Backbone`] and the planner's [`crate::planner::MaxV1`]
//! both hold one.

use std::path::Path;

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::{Device, Tensor, TensorData};

use crate::config::{TextConfig, VisionConfig};
use crate::error::{ModelError, Result};
use crate::export::{ExportPart, NamedTensor, part};
use crate::keys::StoredShapes;
use crate::layers::{linear, project, times_transposed};
use crate::preprocess::PixelValues;
use crate::text::{KvCache, TextModel, TextOutput, argmax, read_back};
use crate::vision::VisionTower;
use crate::weights::Weights;

/// `Qwen2_5_VLModel`: the two towers.
#[derive(Module, Debug)]
pub struct QwenVlModel {
    /// The vision tower.
    pub visual: VisionTower,
    /// The language model.
    pub language_model: TextModel,
}

/// `Qwen2_5_VLForConditionalGeneration`: the towers and the LM head.
#[derive(Module, Debug)]
pub struct QwenVl {
    /// The two towers.
    pub model: QwenVlModel,
    /// The LM head; `None` when it is tied to the token embedding.
    pub lm_head: Option<Linear>,
}

impl QwenVl {
    /// The model of these configs with unloaded parameters (see [`crate::layers`]).
    pub fn skeleton(vision: &VisionConfig, text: &TextConfig, device: &Device) -> Self {
        QwenVl {
            model: QwenVlModel {
                visual: VisionTower::skeleton(vision, device),
                language_model: TextModel::skeleton(text, device),
            },
            lm_head: (!text.tie_word_embeddings).then(|| linear(text.hidden_size, text.vocab_size, false, device)),
        }
    }

    /// Loads the model from the open weights of checkpoint `dir` in one walk over the tree;
    /// tensors beyond the architecture follow [`Weights::check_unused`]. The one loader of both
    /// the backbone and the planner.
    pub fn load(
        w: &mut Weights,
        dir: &Path,
        vision: &VisionConfig,
        text: &TextConfig,
        device: &Device,
    ) -> Result<Self> {
        let skeleton = QwenVl::skeleton(vision, text, device);
        let stored = skeleton.stored_shapes();
        let model = w.load_module(skeleton, "", &stored, device)?;
        for k in w.check_unused(dir, text.tie_word_embeddings)? {
            tracing::warn!("{}: '{k}' skipped: the head is tied to the embedding", dir.display());
        }
        Ok(model)
    }

    /// What the tree alone does not say about the stored shapes (the Conv3d patch embedding).
    pub fn stored_shapes(&self) -> StoredShapes {
        StoredShapes { patch_embed: Some(self.model.visual.patch_embed_shape()) }
    }

    /// Every tensor in the checkpoint's layout and key spelling, LoRA adapters merged.
    pub fn export(&self) -> Vec<NamedTensor> {
        self.export_parts().iter().flat_map(|p| p.tensors()).collect()
    }

    /// [`QwenVl::export`] a block or layer at a time (for [`crate::export::save_model`]), so
    /// merging adapters and reading values back hold one layer's copy at a time, not the model's.
    pub fn export_parts(&self) -> Vec<Box<dyn ExportPart + '_>> {
        let (stored, mut parts) = (self.stored_shapes(), Vec::new());
        self.model.visual.export_parts("model.visual.", &stored, &mut parts);
        self.model.language_model.export_parts("model.language_model.", &stored, &mut parts);
        if let Some(head) = &self.lm_head {
            parts.push(part(head, "lm_head.".into(), &stored));
        }
        parts
    }

    /// The token embeddings of `ids` with the image's vision features in the rows of its image
    /// tokens: the one path from pixels to the language model's input.
    pub fn embed_image(
        &self,
        pixels: &PixelValues,
        ids: &[u32],
        image_token_id: u32,
        device: &Device,
    ) -> Result<Tensor<2>> {
        let features = self.vision_features(pixels, device);
        self.model.language_model.embed(ids, image_token_id, Some(features))
    }

    /// The vision tower's features of one image: `[image tokens, D]`.
    pub fn vision_features(&self, pixels: &PixelValues, device: &Device) -> Tensor<2> {
        let x =
            Tensor::<2>::from_data(TensorData::new(pixels.data.clone(), [pixels.patches(), pixels.row_len]), device);
        self.model.visual.forward(x, &[pixels.grid_thw])
    }

    /// The vision tower's features of several images in one pass, their image tokens one image
    /// after the other (`[sum of image tokens, D]`), as transformers runs a batch's images
    /// (`pixel_values` concatenated, one `image_grid_thw` row each). Every image attends to its
    /// own patches only, so each image's rows are its [`QwenVl::vision_features`].
    pub fn packed_vision_features(&self, pixels: &[&PixelValues], device: &Device) -> Result<Tensor<2>> {
        let row_len = pixels.first().map_or(0, |p| p.row_len);
        if let Some(p) = pixels.iter().find(|p| p.row_len != row_len) {
            return Err(ModelError::Pack(format!("pixel rows of {} and {row_len} values in one pass", p.row_len)));
        }
        let patches: usize = pixels.iter().map(|p| p.patches()).sum();
        let data: Vec<f32> = pixels.iter().flat_map(|p| p.data.iter().copied()).collect();
        let grids: Vec<[u32; 3]> = pixels.iter().map(|p| p.grid_thw).collect();
        let x = Tensor::<2>::from_data(TensorData::new(data, [patches, row_len]), device);
        Ok(self.model.visual.forward(x, &grids))
    }

    /// Runs the decoder over `x` (new tokens) after the tokens in `cache`, appending to it:
    /// every layer's input, the final state and the logits.
    ///
    /// # Shapes
    /// `x`: `[L, D]`, `positions`: L -> hidden states and logits of the L new tokens
    pub fn forward(&self, x: Tensor<2>, positions: &[[i64; 3]], cache: &mut KvCache) -> TextOutput {
        let hidden_states = self.model.language_model.hidden_states(x, positions, cache);
        let logits = self.logits(hidden_states.last().expect("the final state").clone());
        TextOutput { hidden_states, logits }
    }

    /// The language model (the decoder the vision features feed).
    pub fn language_model(&self) -> &TextModel {
        &self.model.language_model
    }

    /// The LM head (the tied embedding when there is no `lm_head`): `[L, D] -> [L, vocab rows]`.
    pub fn logits(&self, h: Tensor<2>) -> Tensor<2> {
        match &self.lm_head {
            Some(head) => project(head, h),
            None => times_transposed(h, self.model.language_model.embedding()),
        }
    }

    /// Greedy decoding with the KV cache after a prefill whose last logits are `last`: the
    /// tokens after the prompt, the first at M-RoPE position `first_pos` (all three axes, as
    /// every text token after the image), until a token of `stop` (not included) or `max_new`
    /// tokens. The last token kept is never fed back: nothing reads what would follow it.
    pub fn greedy(
        &self,
        last: &[f32],
        first_pos: i64,
        max_new: usize,
        stop: &[u32],
        image_token_id: u32,
        cache: &mut KvCache,
    ) -> Result<Vec<u32>> {
        let lm = self.language_model();
        let mut out = Vec::with_capacity(max_new);
        let mut next = argmax(last);
        while !stop.contains(&next) && out.len() < max_new {
            out.push(next);
            if out.len() == max_new {
                break;
            }
            let pos = first_pos + out.len() as i64 - 1;
            let x = lm.embed(&[next], image_token_id, None)?;
            next = argmax(&read_back(self.logits(lm.hidden(x, &[[pos; 3]], cache)), "logits")?);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::QwenVlConfig;
    use crate::error::ModelError;
    use crate::export::{SaveDtype, f32_to_bf16, hf_layout, random_weights, save_model, save_safetensors};

    fn tiny(name: &str) -> (std::path::PathBuf, QwenVlConfig) {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny").join(name);
        let cfg = QwenVlConfig::from_file(&dir.join("config.json")).unwrap();
        (dir, cfg)
    }

    #[test]
    fn one_walk_loads_and_saves_every_checkpoint_tensor_unchanged() {
        let device = Device::flex();
        for name in ["tied", "untied"] {
            let (dir, cfg) = tiny(name);
            let vlm = QwenVl::load(&mut Weights::open(&dir).unwrap(), &dir, &cfg.vision, &cfg.text, &device).unwrap();
            let saved = vlm.export();
            let keys: Vec<(String, Vec<usize>)> = saved.iter().map(|t| (t.key.clone(), t.shape.clone())).collect();
            assert_eq!(keys, hf_layout(&cfg), "{name}: the export's keys and shapes are the layout's, in order");
            assert_eq!(
                keys[0],
                ("visual.patch_embed.proj.weight".into(), vlm.model.visual.patch_embed_shape().to_vec())
            );
            let mut w = Weights::open(&dir).unwrap();
            for t in &saved {
                assert_eq!(w.take_values(&t.key).unwrap(), (t.shape.clone(), t.data.clone()), "{name}: {}", t.key);
            }
        }
    }

    /// How many of `m`'s float parameters are decoded, of how many.
    fn decoded<M: Module>(m: &M) -> (usize, usize) {
        struct Count(usize, usize);
        impl burn::module::ModuleVisitor for Count {
            fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
                self.0 += p.is_initialized() as usize;
                self.1 += 1;
            }
        }
        let mut c = Count(0, 0);
        m.visit(&mut c);
        (c.0, c.1)
    }

    #[test]
    fn tensors_are_read_at_their_first_use_once_and_survive_the_files_removal() {
        let device = Device::flex();
        let (fixture, cfg) = tiny("untied");
        let copy = tempfile::tempdir().unwrap();
        for f in std::fs::read_dir(&fixture).unwrap() {
            let f = f.unwrap().path();
            std::fs::copy(&f, copy.path().join(f.file_name().unwrap())).unwrap();
        }
        let vlm = QwenVl::load(&mut Weights::open(copy.path()).unwrap(), copy.path(), &cfg.vision, &cfg.text, &device)
            .unwrap();
        let (read, all) = decoded(&vlm);
        assert_eq!(read, 0, "loading reads no tensor");
        assert_eq!(all, hf_layout(&cfg).len());
        drop(vlm.lm_head.as_ref().expect("untied").weight.val());
        assert_eq!(decoded(&vlm).0, 1, "the first use reads that tensor alone");
        // A clone shares the pending reads: one decode serves both.
        let twin = vlm.clone();
        // The mapping holds the files' contents after they are removed (a checkpoint replaced
        // by a rename, or deleted, while the model runs).
        drop(copy);
        crate::weights::materialize(&vlm);
        assert_eq!(decoded(&vlm), (all, all));
        assert_eq!(decoded(&twin), (all, all));
        let mut eager = Weights::open(&fixture).unwrap();
        for t in twin.export() {
            assert_eq!(eager.take_values(&t.key).unwrap(), (t.shape.clone(), t.data.clone()), "{}", t.key);
        }
    }

    #[test]
    fn the_model_is_written_a_part_at_a_time_into_the_files_it_is_read_from() {
        let device = Device::flex();
        let (dir, cfg) = tiny("untied");
        let vlm = QwenVl::load(&mut Weights::open(&dir).unwrap(), &dir, &cfg.vision, &cfg.text, &device).unwrap();
        let saved = vlm.export();
        for (dtype, shard_bytes) in [(SaveDtype::F32, 100_000), (SaveDtype::Bf16, u64::MAX)] {
            let d = tempfile::tempdir().unwrap();
            let files = save_model(d.path(), &vlm.export_parts(), dtype, shard_bytes).unwrap();
            if shard_bytes == u64::MAX {
                assert_eq!(files, vec![d.path().join("model.safetensors")], "one file when it fits");
            } else {
                assert!(files.len() > 3 && d.path().join("model.safetensors.index.json").is_file(), "{files:?}");
            }
            let mut w = Weights::open(d.path()).unwrap();
            for t in &saved {
                let (shape, values) = w.take_values(&t.key).unwrap();
                assert_eq!(shape, t.shape, "{}", t.key);
                let want: Vec<f32> = match dtype {
                    SaveDtype::F32 => t.data.clone(),
                    SaveDtype::Bf16 => t.data.iter().map(|&v| f32::from_bits((f32_to_bf16(v) as u32) << 16)).collect(),
                };
                assert_eq!(values, want, "{dtype:?}: {}", t.key);
            }
        }
    }

    #[test]
    fn a_part_that_disagrees_with_its_layout_is_refused_and_leaves_no_file() {
        struct Wrong;
        impl ExportPart for Wrong {
            fn layout(&self) -> Vec<(String, Vec<usize>)> {
                vec![("a".into(), vec![2])]
            }
            fn tensors(&self) -> Vec<NamedTensor> {
                vec![NamedTensor { key: "a".into(), shape: vec![3], data: vec![0.0; 3] }]
            }
        }
        let d = tempfile::tempdir().unwrap();
        let parts: Vec<Box<dyn ExportPart>> = vec![Box::new(Wrong)];
        let err = save_model(d.path(), &parts, SaveDtype::F32, u64::MAX).unwrap_err().to_string();
        assert!(err.contains("model.safetensors") && err.contains("'a' [3]") && err.contains("'a' [2]"), "{err}");
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 0, "no file, no temporary");
    }

    #[test]
    fn a_missing_or_misshapen_tensor_is_named_with_its_stored_shape() {
        let device = Device::flex();
        let (_, cfg) = tiny("untied");
        let d = tempfile::tempdir().unwrap();
        let mut tensors = random_weights(&cfg, 3);
        let q = tensors.iter().position(|t| t.key == "model.layers.1.self_attn.q_proj.weight").unwrap();
        let removed = tensors.remove(q);
        save_safetensors(&d.path().join("model.safetensors"), &tensors, SaveDtype::F32).unwrap();
        let e =
            QwenVl::load(&mut Weights::open(d.path()).unwrap(), d.path(), &cfg.vision, &cfg.text, &device).unwrap_err();
        assert!(
            matches!(&e, ModelError::MissingTensor { key, expected: Some(s), .. }
                if key == "model.layers.1.self_attn.q_proj.weight" && *s == removed.shape),
            "{e:?}"
        );
        // Every missing tensor is named, with its shape.
        let v = tensors.iter().position(|t| t.key == "visual.merger.mlp.2.bias").unwrap();
        let bias = tensors.remove(v);
        save_safetensors(&d.path().join("model.safetensors"), &tensors, SaveDtype::F32).unwrap();
        let e =
            QwenVl::load(&mut Weights::open(d.path()).unwrap(), d.path(), &cfg.vision, &cfg.text, &device).unwrap_err();
        let want = vec![(bias.key.clone(), bias.shape.clone()), (removed.key.clone(), removed.shape.clone())];
        assert!(matches!(&e, ModelError::MissingTensors { keys, .. } if *keys == want), "{e:?}");
        assert!(e.to_string().contains("2 tensors the architecture of config.json needs are missing"), "{e}");
        tensors.insert(v, bias);
        // A linear weight stored as Burn's [in, out] instead of PyTorch's [out, in].
        tensors.insert(q, removed);
        let g = tensors.iter().position(|t| t.key == "model.layers.1.mlp.gate_proj.weight").unwrap();
        let stored = tensors[g].shape.clone();
        tensors[g].shape.reverse();
        save_safetensors(&d.path().join("model.safetensors"), &tensors, SaveDtype::F32).unwrap();
        let e =
            QwenVl::load(&mut Weights::open(d.path()).unwrap(), d.path(), &cfg.vision, &cfg.text, &device).unwrap_err();
        assert!(
            matches!(&e, ModelError::ShapeMismatch { key, expected, found, .. }
                if key == "model.layers.1.mlp.gate_proj.weight" && *expected == stored && found[0] == stored[1]),
            "{e:?}"
        );
    }
}
