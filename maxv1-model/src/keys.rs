//! Module paths are checkpoint keys. The model's fields nest as transformers' modules do
//! (`Qwen2_5_VLForConditionalGeneration` @ 5.27.1: `model.visual.blocks.N.attn.qkv`,
//! `model.language_model.layers.N.self_attn.q_proj`, `model.visual.merger.mlp.0`, `lm_head`),
//! so the path Burn reports while walking the tree *is* the tensor's name, and loading
//! ([`crate::weights::Weights::load_module`]), saving ([`crate::export::tensors_of`]), the key
//! list ([`crate::export::layout_of`]) and LoRA targeting all come from one walk.
//!
//! Two rules relate a path to the stored tensor: the key is written in the hub's spelling
//! ([`hub_key`]), and a linear weight is stored as PyTorch's `[out, in]`, the transpose of
//! Burn's `[in, out]` (the patch embedding's as the Conv3d `[out, C, T, P, P]`, see
//! [`StoredShapes`]).

/// The patch embedding's key (a Conv3d with stride = kernel, run as a matrix product).
pub const PATCH_EMBED: &str = "visual.patch_embed.proj.weight";

/// The hub spelling of a key: transformers 5.x's in-memory names `model.visual.*` and
/// `model.language_model.*` are stored as `visual.*` and `model.*` in the hub's files.
pub fn hub_key(key: &str) -> String {
    if let Some(rest) = key.strip_prefix("model.visual.") {
        format!("visual.{rest}")
    } else if let Some(rest) = key.strip_prefix("model.language_model.") {
        format!("model.{rest}")
    } else {
        key.to_string()
    }
}

/// The path of a module walk: the names entered so far with their containers' types, as Burn's
/// `ModuleVisitor` / `ModuleMapper` report them.
#[derive(Debug, Default, Clone)]
pub struct ModulePath(Vec<(String, String)>);

impl ModulePath {
    /// Enters `name` of a container of type `container` (`Struct:Linear`, `Vec`, ...).
    pub fn enter(&mut self, name: &str, container: &str) {
        self.0.push((name.to_string(), container.to_string()));
    }

    /// Leaves the innermost name.
    pub fn exit(&mut self) {
        self.0.pop();
    }

    /// The path so far, `model.language_model.layers.3.self_attn.q_proj.weight`.
    pub fn joined(&self) -> String {
        self.0.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>().join(".")
    }

    /// The checkpoint key of the current parameter under `prefix` (`""`, or e.g.
    /// `waypoint_head.` for a module saved on its own), in the hub's spelling.
    pub fn key(&self, prefix: &str) -> String {
        hub_key(&format!("{prefix}{}", self.joined()))
    }

    /// Whether the current parameter is the weight of a `Linear` (stored transposed).
    pub fn is_linear_weight(&self) -> bool {
        matches!(self.0.last(), Some((n, c)) if n == "weight" && c == "Struct:Linear")
    }

    /// `Some(key)` when the current parameter is a LoRA factor: `<adapted weight's path>.lora_a`
    /// or `.lora_b` (Burn's adapter is the `lora` reparameterization with factors `a`, `b`).
    pub fn factor_key(&self) -> Option<String> {
        match self.0.as_slice() {
            [base @ .., (lora, _), (ab, _)] if lora == "lora" && (ab == "a" || ab == "b") => {
                let base: Vec<&str> = base.iter().map(|(n, _)| n.as_str()).collect();
                Some(format!("{}.lora_{ab}", base.join(".")))
            }
            _ => None,
        }
    }
}

/// The stored shape of a parameter that the module alone does not tell: the patch embedding's
/// Conv3d `[hidden, C, T, P, P]` (Burn holds it as the matrix `[C * T * P * P, hidden]`).
#[derive(Debug, Clone, Default)]
pub struct StoredShapes {
    /// The Conv3d shape of [`PATCH_EMBED`], where the tree has a vision tower.
    pub patch_embed: Option<[usize; 5]>,
}

impl StoredShapes {
    /// The stored shape of the parameter `key` whose Burn shape is `dims`.
    pub fn of(&self, key: &str, dims: &[usize], linear_weight: bool) -> Vec<usize> {
        match (self.patch_embed, linear_weight, dims) {
            (Some(conv), true, _) if key == PATCH_EMBED => conv.to_vec(),
            (_, true, &[d_in, d_out]) => vec![d_out, d_in],
            _ => dims.to_vec(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_become_hub_keys_and_linear_weights_are_recognised() {
        let mut p = ModulePath::default();
        for (n, c) in [
            ("model", "Struct:QwenVl"),
            ("language_model", "Struct:QwenVlModel"),
            ("layers", "Struct:TextModel"),
            ("3", "Vec"),
            ("self_attn", "Struct:DecoderLayer"),
            ("q_proj", "Struct:Attention"),
            ("weight", "Struct:Linear"),
        ] {
            p.enter(n, c);
        }
        assert_eq!(p.key(""), "model.layers.3.self_attn.q_proj.weight");
        assert!(p.is_linear_weight());
        assert_eq!(p.factor_key(), None);
        p.enter("lora", "Reparameterization");
        p.enter("a", "Struct:LoraAdapter");
        assert_eq!(p.factor_key().as_deref(), Some("model.language_model.layers.3.self_attn.q_proj.weight.lora_a"));
        assert!(!p.is_linear_weight());
        assert_eq!(hub_key("model.visual.merger.mlp.0.bias"), "visual.merger.mlp.0.bias");
        assert_eq!(hub_key("lm_head.weight"), "lm_head.weight");
        let s = StoredShapes { patch_embed: Some([32, 3, 2, 14, 14]) };
        assert_eq!(s.of(PATCH_EMBED, &[1176, 32], true), vec![32, 3, 2, 14, 14]);
        assert_eq!(s.of("model.layers.0.mlp.up_proj.weight", &[8, 24], true), vec![24, 8]);
        assert_eq!(s.of("model.norm.weight", &[8], false), vec![8]);
    }
}
