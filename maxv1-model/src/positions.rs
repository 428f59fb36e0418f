//! Positions of Qwen2.5-VL (transformers `modeling_qwen2_5_vl.py` @ 5.27.1: `rot_pos_emb`,
//! `get_window_index`, `get_rope_index`).

use crate::error::{ModelError, Result};

/// `(h, w)` rotary position of every patch, in patch (merge-block) order, for each image's
/// `[t, gh, gw]` grid; repeated `t` times.
pub fn vision_rotary_ids(grids: &[[u32; 3]], merge: u32) -> Vec<[u32; 2]> {
    let mut out = Vec::new();
    for &[t, gh, gw] in grids {
        for _ in 0..t {
            for bh in 0..gh / merge {
                for bw in 0..gw / merge {
                    for mh in 0..merge {
                        for mw in 0..merge {
                            out.push([bh * merge + mh, bw * merge + mw]);
                        }
                    }
                }
            }
        }
    }
    out
}

/// The vision tower's window attention layout.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WindowLayout {
    /// Merged-token order inside windows (`window_index`): merged token `window_index[i]` goes to
    /// place `i`.
    pub window_index: Vec<usize>,
    /// Patch boundaries of the windows (`cu_window_seqlens`, empty windows removed).
    pub cu_window_seqlens: Vec<usize>,
    /// Patch boundaries of the frames for the full-attention blocks (`cu_seqlens`).
    pub cu_seqlens: Vec<usize>,
}

/// `get_window_index`: windows of `window_size / merge / patch` merged tokens per side (4 for
/// Qwen2.5-VL's 112 / 2 / 14), padded to whole windows (a full pad of 4 when the side is already
/// a multiple), in window order.
pub fn window_layout(grids: &[[u32; 3]], merge: u32, patch: u32, window_size: u32) -> WindowLayout {
    let ws = (window_size / merge / patch) as usize;
    let unit = (merge * merge) as usize;
    let mut window_index = Vec::new();
    let mut cu = vec![0usize];
    let mut offset = 0usize;
    for &[t, gh, gw] in grids {
        let (t, lh, lw) = (t as usize, (gh / merge) as usize, (gw / merge) as usize);
        let (pad_h, pad_w) = (ws - lh % ws, ws - lw % ws);
        let (nh, nw) = ((lh + pad_h) / ws, (lw + pad_w) / ws);
        for ti in 0..t {
            for wh in 0..nh {
                for ww in 0..nw {
                    let mut count = 0;
                    for y in wh * ws..(wh + 1) * ws {
                        for x in ww * ws..(ww + 1) * ws {
                            if y < lh && x < lw {
                                window_index.push(offset + ti * lh * lw + y * lw + x);
                                count += 1;
                            }
                        }
                    }
                    let next = cu.last().copied().unwrap_or(0) + count * unit;
                    // unique_consecutive: an empty window adds no boundary.
                    if cu.last() != Some(&next) {
                        cu.push(next);
                    }
                }
            }
        }
        offset += t * lh * lw;
    }
    let mut cu_seqlens = vec![0usize];
    for &[t, gh, gw] in grids {
        for _ in 0..t {
            cu_seqlens.push(cu_seqlens.last().copied().unwrap_or(0) + (gh * gw) as usize);
        }
    }
    WindowLayout { window_index, cu_window_seqlens: cu, cu_seqlens }
}

/// 3-D M-RoPE positions `[t, h, w]` per token and the rope delta.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RopePositions {
    /// `positions[axis][token]`, axes t, h, w.
    pub positions: [Vec<i64>; 3],
    /// `max(position) + 1 - len`: while decoding, absolute token index i gets `i + rope_delta` on
    /// all three axes.
    pub rope_delta: i64,
}

/// `get_rope_index` for one sequence: text tokens count up on all three axes; each run of
/// `image_token_id` tokens is one image per grid, in order (its `t * gh * gw / merge^2` tokens),
/// placed at `(cur + ti, cur + hi, cur + wi)` over its merged grid, after which counting resumes
/// one past the run's largest position. Images use a temporal interval of 1.
pub fn rope_index(input_ids: &[u32], image_token_id: u32, grids: &[[u32; 3]], merge: u32) -> Result<RopePositions> {
    let mut pos: [Vec<i64>; 3] = std::array::from_fn(|_| Vec::with_capacity(input_ids.len()));
    let mut cur: i64 = 0;
    let mut images = grids.iter();
    let mut i = 0;
    while i < input_ids.len() {
        if input_ids[i] != image_token_id {
            for axis in &mut pos {
                axis.push(cur);
            }
            cur += 1;
            i += 1;
            continue;
        }
        let &[t, gh, gw] = images.next().ok_or_else(|| {
            ModelError::PromptImages(format!("image token at position {i} but only {} image grids", grids.len()))
        })?;
        let (lh, lw) = ((gh / merge) as i64, (gw / merge) as i64);
        let n = (t as i64 * lh * lw) as usize;
        if input_ids[i..].len() < n || input_ids[i..i + n].iter().any(|&id| id != image_token_id) {
            return Err(ModelError::PromptImages(format!(
                "the image at token {i} has grid {:?} and needs {n} consecutive image tokens",
                [t, gh, gw]
            )));
        }
        let mut top = cur;
        for ti in 0..t as i64 {
            for hi in 0..lh {
                for wi in 0..lw {
                    pos[0].push(cur + ti);
                    pos[1].push(cur + hi);
                    pos[2].push(cur + wi);
                    top = top.max(cur + ti.max(hi).max(wi));
                }
            }
        }
        cur = top + 1;
        i += n;
    }
    if images.next().is_some() {
        return Err(ModelError::PromptImages(format!("{} image grids but fewer images in the prompt", grids.len())));
    }
    let max = pos.iter().flatten().copied().max().unwrap_or(-1);
    Ok(RopePositions { rope_delta: max + 1 - input_ids.len() as i64, positions: pos })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_index_tiny_example_of_the_spec() {
        // Grid (1, 16, 22): merged 8 x 11, windows of 4 x 4 with the last column padded.
        let l = window_layout(&[[1, 16, 22]], 2, 14, 112);
        assert_eq!(&l.window_index[..9], &[0, 1, 2, 3, 11, 12, 13, 14, 22]);
        assert_eq!(l.cu_window_seqlens, vec![0, 64, 128, 176, 240, 304, 352]);
        assert_eq!(l.cu_seqlens, vec![0, 352]);
        let mut sorted = l.window_index.clone();
        sorted.sort();
        assert_eq!(sorted, (0..88).collect::<Vec<_>>());
    }

    #[test]
    fn window_index_of_two_images_and_a_multiple_of_four() {
        // (1, 8, 8): merged 4 x 4, a full pad of 4 on each side, so one real window and three empty.
        let l = window_layout(&[[1, 8, 8], [1, 4, 4]], 2, 14, 112);
        assert_eq!(&l.window_index[..16], &(0..16).collect::<Vec<_>>()[..]);
        assert_eq!(&l.window_index[16..], &[16, 17, 18, 19]);
        assert_eq!(l.cu_window_seqlens, vec![0, 64, 80]);
        assert_eq!(l.cu_seqlens, vec![0, 64, 80]);
    }

    #[test]
    fn rotary_ids_follow_the_patch_order() {
        let ids = vision_rotary_ids(&[[1, 4, 4]], 2);
        assert_eq!(&ids[..6], &[[0, 0], [0, 1], [1, 0], [1, 1], [0, 2], [0, 3]]);
        assert_eq!(ids.len(), 16);
    }

    #[test]
    fn rope_index_tiny_example_of_the_spec() {
        // 15 text tokens, an image of grid (1, 16, 22) = 88 tokens, then 3 text tokens.
        let img = 9u32;
        let mut ids = vec![1u32; 15];
        ids.extend(std::iter::repeat_n(img, 88));
        ids.extend([2, 3, 4]);
        let r = rope_index(&ids, img, &[[1, 16, 22]], 2).unwrap();
        assert_eq!(r.positions[0][14], 14);
        assert!(r.positions[0][15..103].iter().all(|&t| t == 15));
        assert_eq!((r.positions[1][15], r.positions[1][102]), (15, 22));
        assert_eq!((r.positions[2][15], r.positions[2][25], r.positions[2][26]), (15, 25, 15));
        assert_eq!(r.positions[0][103], 26);
        assert_eq!(r.positions[2][105], 28);
        assert_eq!(r.rope_delta, 29 - 106);
        // Text only: arange on all axes, delta 0.
        let t = rope_index(&[5, 6, 7], img, &[], 2).unwrap();
        assert_eq!(t.positions, [vec![0, 1, 2], vec![0, 1, 2], vec![0, 1, 2]]);
        assert_eq!(t.rope_delta, 0);
        // Mismatches are errors.
        assert!(rope_index(&ids[..50], img, &[[1, 16, 22]], 2).unwrap_err().to_string().contains("88 consecutive"));
        assert!(rope_index(&ids, img, &[], 2).is_err());
        assert!(rope_index(&[1, 2], img, &[[1, 4, 4]], 2).is_err());
    }
}
