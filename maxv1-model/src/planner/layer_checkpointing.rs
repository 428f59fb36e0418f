//! Gradient checkpointing a decoder layer at a time, as transformers' `gradient_checkpointing`
//! does (`modeling_qwen2_5_vl.py` @ 5.27.1 wraps each `Qwen2_5_VLDecoderLayer` in
//! `torch.utils.checkpoint`): the forward pass keeps only each layer's input, and the backward
//! pass recomputes one layer at a time from it, takes that layer's gradients, and frees its graph
//! before the layer below.
//!
//! Burn's own checkpointing (`Device::gradient_checkpointing`) keeps the output of every
//! compute-bound operation of every layer, so a step's graph still grows with the layers times
//! the tokens; at native nuScenes resolution (1,870 tokens) the 3B decoder's did not fit 24 GB.
//! Here the graph held at any time is one layer's, besides the layers' inputs (`layers x L x D`).
//!
//! The backward of a layer is the vector-Jacobian product of its recomputed output with the
//! gradient arriving from above: the backward pass of `sum(out * g)`, whose gradient with respect
//! to `out` is `g`. So the gradients are those of the whole graph, summed in another order (and
//! tested against it). The recomputed layers are the model's own forward, LoRA adapters
//! included, on the same autodiff device.
//!
//! Segments, from the top: the head (final norm, then the waypoint head or the LM head, and the
//! caller's loss), each decoder layer, and the decoder's input (token embeddings, the waypoint
//! encoder; the vision tower only when it has a parameter that trains, else its features from
//! the forward pass are reused as they are).

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{GradientsAccumulator, GradientsParams};
use burn::tensor::{Gradients, Tensor};

use super::{MaxV1, NUM_WAYPOINTS, Sample};
use crate::error::Result;
use crate::text::{Rope, TextModel};

/// What a checkpointed forward pass keeps for its backward pass.
#[derive(Debug)]
pub struct CheckpointedPass<'a> {
    sample: &'a Sample,
    /// The waypoints fed to the placeholders (regression); `None` for the text baseline.
    prev: Option<Tensor<2>>,
    /// The vision features, without autodiff: reused when the vision tower is frozen.
    features: Tensor<2>,
    /// The input of each decoder layer, without autodiff.
    inputs: Vec<Tensor<2>>,
    /// The last layer's output at the `last` rows, a leaf that requires its gradient: the
    /// head's segment starts here.
    top: Tensor<2>,
    rope: Rope,
    /// The sequence's last rows the loss reads (the placeholders, or the answer's and the row
    /// before it).
    last: usize,
}

/// The rows layer `li` computes: the `last` rows the loss reads at the top layer, all below it.
fn top_rows(lm: &TextModel, li: usize, last: usize) -> Option<usize> {
    (li + 1 == lm.num_layers()).then_some(last)
}

/// Whether any parameter of a module trains.
#[derive(Default)]
struct Trains(bool);

impl ModuleVisitor for Trains {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0 |= param.is_require_grad();
    }
}

pub(super) fn trains<M: Module>(m: &M) -> bool {
    let mut v = Trains::default();
    m.visit(&mut v);
    v.0
}

impl MaxV1 {
    /// [`MaxV1::forward_waypoints`] checkpointed a layer at a time: the 10 predicted waypoints,
    /// computed from the pass's top leaf, and the pass for [`MaxV1::checkpointed_backward`].
    /// `features`: the image's vision features when computed before (a frozen tower's; see
    /// [`MaxV1::forward_waypoints_from`]).
    pub fn checkpointed_waypoints<'a>(
        &self,
        s: &'a Sample,
        prev: Tensor<2>,
        features: Option<Tensor<2>>,
    ) -> Result<(Tensor<2>, CheckpointedPass<'a>)> {
        self.check_waypoint_sample(s)?;
        let pass = self.checkpointed_forward(s, Some(prev), features, NUM_WAYPOINTS)?;
        let h = self.vlm.language_model().final_norm(pass.top.clone());
        Ok((self.waypoint_head.decode(h), pass))
    }

    /// [`MaxV1::answer_logits`] checkpointed a layer at a time.
    pub fn checkpointed_answer_logits<'a>(&self, s: &'a Sample) -> Result<(Tensor<2>, CheckpointedPass<'a>)> {
        let n = super::answer_tokens(s)?;
        // The last n rows fed (prompt_len - 1 ..= L - 2) predict the answer's n tokens.
        let pass = self.checkpointed_forward(s, None, None, n)?;
        let h = self.vlm.language_model().final_norm(pass.top.clone());
        Ok((self.vlm.logits(h), pass))
    }

    /// The forward pass without a graph (the model without autodiff), keeping each layer's
    /// input; the top layer's output for the sequence's `last` rows only (the rows the loss reads).
    fn checkpointed_forward<'a>(
        &self,
        s: &'a Sample,
        prev: Option<Tensor<2>>,
        features: Option<Tensor<2>>,
        last: usize,
    ) -> Result<CheckpointedPass<'a>> {
        let plain = self.valid();
        let features = match features {
            Some(f) => f.inner(),
            None => plain.vision_features(s),
        };
        let mut x = plain.decoder_input(s, prev.clone().map(Tensor::inner), features.clone())?;
        // Built once on the autodiff device, for the backward's recomputed layers; the forward
        // pass takes the same tables without autodiff.
        // The rows decoder_input fed (a text answer's last token is not).
        let rope = self.vlm.language_model().rope(&s.positions[..x.dims()[0]], &self.device());
        let plain_rope = rope.inner();
        let lm = plain.vlm.language_model();
        let mut inputs = Vec::with_capacity(lm.num_layers());
        for li in 0..lm.num_layers() {
            inputs.push(x.clone());
            x = lm.layer(li, x, &plain_rope, top_rows(lm, li, last))?;
        }
        Ok(CheckpointedPass { sample: s, prev, features, inputs, top: x.autodiff().require_grad(), rope, last })
    }

    /// The decoder's input of `s`: with `prev`, a waypoint sample's.
    fn decoder_input(&self, s: &Sample, prev: Option<Tensor<2>>, features: Tensor<2>) -> Result<Tensor<2>> {
        match prev {
            Some(prev) => self.waypoint_input(s, prev, features),
            None => self.vlm.language_model().embed(s.answer_input().0, self.image_token_id as u32, Some(features)),
        }
    }

    /// The gradients of every parameter of the loss whose backward pass gave `grads`, the loss
    /// computed from what [`MaxV1::checkpointed_waypoints`] or
    /// [`MaxV1::checkpointed_answer_logits`] returned with `pass`: the head's gradients from
    /// `grads`, then each decoder layer's from the top down, then the decoder input's.
    pub fn checkpointed_backward(&self, pass: CheckpointedPass<'_>, mut grads: Gradients) -> Result<GradientsParams> {
        let lm = self.vlm.language_model();
        let mut sum = GradientsAccumulator::new();
        let mut from_above = pass.top.grad_remove(&mut grads);
        sum.accumulate(self, GradientsParams::from_grads(grads, self));
        let mut inputs = pass.inputs;
        // Each layer's input is dropped once its layer's backward is done.
        while let Some(input) = inputs.pop() {
            let Some(g) = from_above else { break };
            let x = input.autodiff().require_grad();
            let li = inputs.len();
            let out = lm.layer(li, x.clone(), &pass.rope, top_rows(lm, li, pass.last))?;
            let mut grads = (out * g.autodiff()).sum().backward();
            from_above = x.grad_remove(&mut grads);
            sum.accumulate(self, GradientsParams::from_grads(grads, self));
        }
        if let Some(g) = from_above {
            let features =
                if self.vision_trains() { self.vision_features(pass.sample) } else { pass.features.autodiff() };
            let x = self.decoder_input(pass.sample, pass.prev, features)?;
            if x.is_tracked() {
                sum.accumulate(self, GradientsParams::from_grads((x * g.autodiff()).sum().backward(), self));
            }
        }
        Ok(sum.grads())
    }
}
