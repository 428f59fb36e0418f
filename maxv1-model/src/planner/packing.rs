//! A training micro-batch as one packed pass: the vision tower over all its images at once,
//! then the decoder over all its samples together (waypoint samples: their prompts prefilled
//! together, then all their placeholders over the prompts' cache; text-baseline samples: their
//! whole sequences). The samples' tokens are packed one sequence after the other
//! ([`PackedKvCache`]), nothing padded, each sample attending to its own tokens only, so every
//! sample's result is its own ([`MaxV1::forward_waypoints`], [`MaxV1::answer_logits`]) up to float summation order,
//! while each projection and MLP is one product over the whole micro-batch instead of one per
//! sample (transformers trains a batch as one `[B, L]` pass the same way).

use burn::tensor::{Tensor, TensorData};

use super::{MaxV1, NUM_WAYPOINTS, Sample};
use crate::error::{ModelError, Result};
use crate::text::{PackedKvCache, read_back};

impl MaxV1 {
    /// The vision features of each sample's image (`[image tokens, D]` each), from one pass of
    /// the vision tower over all the images.
    pub fn packed_vision_features(&self, samples: &[&Sample]) -> Result<Vec<Tensor<2>>> {
        let pixels: Vec<_> = samples.iter().map(|s| &s.pixels).collect();
        let all = self.vlm.packed_vision_features(&pixels, &self.device())?;
        let mut at = 0;
        let mut out = Vec::with_capacity(samples.len());
        for s in samples {
            let n = s.ids[..s.prompt_len].iter().filter(|&&t| t as usize == self.image_token_id).count();
            if at + n > all.dims()[0] {
                return Err(ModelError::PromptImages(format!(
                    "{n} image tokens after {at} of the pass's {} vision features",
                    all.dims()[0]
                )));
            }
            out.push(all.clone().narrow(0, at, n));
            at += n;
        }
        Ok(out)
    }

    /// The prompts of `samples` (their images as `features`, one per sample) prefilled together
    /// into a fresh packed cache: [`MaxV1::prompt_cache`] for a micro-batch.
    pub fn packed_prompt_cache(&self, samples: &[&Sample], features: Vec<Tensor<2>>) -> Result<PackedKvCache> {
        if features.len() != samples.len() {
            return Err(ModelError::Pack(format!("{} images' features for {} samples", features.len(), samples.len())));
        }
        let mut rows = Vec::with_capacity(samples.len());
        for (s, f) in samples.iter().zip(features) {
            self.check_waypoint_sample(s)?;
            rows.push(self.prompt_input(s, f)?);
        }
        let positions: Vec<[i64; 3]> =
            samples.iter().flat_map(|s| s.positions[..s.prompt_len].iter().copied()).collect();
        let lens: Vec<usize> = samples.iter().map(|s| s.prompt_len).collect();
        let mut cache = PackedKvCache::default();
        self.vlm.language_model().fill_cache_packed(Tensor::cat(rows, 0), &positions, &lens, &mut cache)?;
        Ok(cache)
    }

    /// The waypoints (metres, `[B, 10, 2]`) of each sample's placeholders fed `prev[b]`
    /// (`[B, 10, 2]`, `prev[b, 0] = (0, 0)`) after the prompts held in `cache`
    /// ([`MaxV1::packed_prompt_cache`] of the same samples; it is left as it was):
    /// [`MaxV1::waypoints_after`] for a micro-batch.
    pub fn packed_waypoints_after(
        &self,
        samples: &[&Sample],
        prev: Tensor<3>,
        cache: &PackedKvCache,
    ) -> Result<Tensor<3>> {
        let b = samples.len();
        check_prompts_cached(samples, cache)?;
        if prev.dims() != [b, NUM_WAYPOINTS, 2] {
            return Err(ModelError::Pack(format!("fed waypoints {:?} for {b} samples", prev.dims())));
        }
        let mut ids = Vec::with_capacity(b * NUM_WAYPOINTS);
        let mut positions = Vec::with_capacity(b * NUM_WAYPOINTS);
        for s in samples {
            self.check_waypoint_sample(s)?;
            ids.extend_from_slice(&s.ids[s.prompt_len..]);
            positions.extend_from_slice(&s.positions[s.prompt_len..]);
        }
        let token = self.vlm.language_model().embed(&ids, self.image_token_id as u32, None)?;
        let emb = token + self.waypoint_head.encode(prev.reshape([b * NUM_WAYPOINTS, 2]));
        let new = vec![NUM_WAYPOINTS; b];
        let h = self.vlm.language_model().hidden_packed(emb, &positions, &new, &mut cache.clone())?;
        Ok(self.waypoint_head.decode(h).reshape([b, NUM_WAYPOINTS, 2]))
    }

    /// The waypoints (metres) of each sample's placeholders decoded one after the other after
    /// the prompts held in `cache` ([`MaxV1::packed_prompt_cache`] of the same samples; it is
    /// left as it was), placeholder 0 fed (0, 0) and placeholder t >= 1 fed `feed(t, predicted)`,
    /// `predicted` holding each sample's prediction at placeholder t - 1: what it returns, one
    /// waypoint per sample, is what that placeholder reads. Scheduled sampling's first pass as
    /// the paper's equations read (the prediction fed at t - 1 made from the inputs mixed
    /// before it); [`MaxV1::packed_waypoints_after`] of the inputs `feed` chose gives the same
    /// predictions up to float summation order.
    pub fn packed_waypoints_fed(
        &self,
        samples: &[&Sample],
        cache: &PackedKvCache,
        mut feed: impl FnMut(usize, &[[f32; 2]]) -> Vec<[f32; 2]>,
    ) -> Result<Vec<[[f32; 2]; NUM_WAYPOINTS]>> {
        let b = samples.len();
        check_prompts_cached(samples, cache)?;
        for s in samples {
            self.check_waypoint_sample(s)?;
        }
        let device = self.device();
        let lm = self.vlm.language_model();
        let mut cache = cache.clone();
        let mut fed = vec![[0.0f32; 2]; b];
        let mut out = vec![[[0.0f32; 2]; NUM_WAYPOINTS]; b];
        for t in 0..NUM_WAYPOINTS {
            let ids: Vec<u32> = samples.iter().map(|s| s.ids[s.prompt_len + t]).collect();
            let positions: Vec<[i64; 3]> = samples.iter().map(|s| s.positions[s.prompt_len + t]).collect();
            let prev = Tensor::<2>::from_data(TensorData::new(fed.concat(), [b, 2]), &device);
            let emb = lm.embed(&ids, self.image_token_id as u32, None)? + self.waypoint_head.encode(prev);
            let h = lm.hidden_packed(emb, &positions, &vec![1; b], &mut cache)?;
            let w = read_back(self.waypoint_head.decode(h), "the waypoints of a sequential pass")?;
            let predicted: Vec<[f32; 2]> = w.chunks_exact(2).map(|p| [p[0], p[1]]).collect();
            for (row, p) in out.iter_mut().zip(&predicted) {
                row[t] = *p;
            }
            if t + 1 < NUM_WAYPOINTS {
                fed = feed(t + 1, &predicted);
                if fed.len() != b {
                    return Err(ModelError::Pack(format!("{} waypoints fed to {b} samples", fed.len())));
                }
            }
        }
        Ok(out)
    }

    /// [`MaxV1::answer_logits`] of each text-baseline sample of a micro-batch, from one packed
    /// pass over their whole sequences (the LM head over all their answer rows at once).
    pub fn packed_answer_logits(&self, samples: &[&Sample]) -> Result<Vec<Tensor<2>>> {
        let answers = samples.iter().map(|s| super::answer_tokens(s)).collect::<Result<Vec<_>>>()?;
        let features = self.packed_vision_features(samples)?;
        // Each sample fed all but its answer's last token (a target only); its last n rows
        // (prompt_len - 1 ..= L - 2) predict: row r of its block predicts ids[prompt_len + r].
        let fed: Vec<(&[u32], &[[i64; 3]])> = samples.iter().map(|s| s.answer_input()).collect();
        let mut rows = Vec::with_capacity(samples.len());
        for (&(ids, _), f) in fed.iter().zip(features) {
            rows.push(self.vlm.language_model().embed(ids, self.image_token_id as u32, Some(f))?);
        }
        let lens: Vec<usize> = fed.iter().map(|(ids, _)| ids.len()).collect();
        let positions: Vec<[i64; 3]> = fed.iter().flat_map(|(_, p)| p.iter().copied()).collect();
        let lm = self.vlm.language_model();
        let h =
            lm.hidden_packed_last(Tensor::cat(rows, 0), &positions, &lens, &answers, &mut PackedKvCache::default())?;
        let logits = self.vlm.logits(h);
        let mut out = Vec::with_capacity(samples.len());
        let mut row = 0;
        for n in answers {
            out.push(logits.clone().narrow(0, row, n));
            row += n;
        }
        Ok(out)
    }
}

/// Refuses a packed cache that does not hold exactly the prompts of `samples`.
fn check_prompts_cached(samples: &[&Sample], cache: &PackedKvCache) -> Result<()> {
    let prompts: Vec<usize> = samples.iter().map(|s| s.prompt_len).collect();
    if cache.seq_lens() != prompts {
        return Err(ModelError::Pack(format!("a cache of {:?} tokens for prompts of {prompts:?}", cache.seq_lens())));
    }
    Ok(())
}
