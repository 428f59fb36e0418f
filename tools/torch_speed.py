"""PyTorch side of the CPU speed comparison (docs/benchmarks.md).

Builds the same random mid-size Qwen2.5-VL config as `maxv1-model/benches/trajectory.rs` and
`maxv1-train/benches/train_step.rs` (vision depth 8 width 512, LLM 8 layers width 1024, vocab
512, a 448x252 image = 18 x 32 patches, 265 prompt tokens) and times, in f32 on the given
threads, with eager and sdpa attention:
  - prefill (vision tower + decoder over the prompt, cache filled),
  - one cached decode step,
  - one trajectory (prefill + 10 cached steps through a 2-layer head, as maxv1 decodes),
  - one training step: batch 4 teacher-forced, 10 waypoint tokens + 2-layer MLPs, L2 loss,
    backward, AdamW.
Usage: python tools/torch_speed.py --threads 2 [--size mid|tiny]
"""
import argparse
import json
import time

import torch
from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

from torch_planner import teacher_forced_loss, waypoint_head


SIZES = {
    # name: (text, vision, image grid (h, w) in patches, prompt tokens) as the Rust benches see them.
    "mid": (dict(hidden_size=1024, intermediate_size=2816, num_hidden_layers=8, num_attention_heads=16,
                 num_key_value_heads=2, mrope_section=[8, 12, 12]),
            dict(depth=8, hidden_size=512, num_heads=8, intermediate_size=1368, out_hidden_size=1024,
                 fullatt_block_indexes=[3, 7]), (18, 32), 265),
    "tiny": (dict(hidden_size=128, intermediate_size=256, num_hidden_layers=2, num_attention_heads=4,
                  num_key_value_heads=2, mrope_section=[4, 6, 6], rope_theta=10.0),
             dict(depth=2, hidden_size=64, num_heads=4, intermediate_size=96, out_hidden_size=128,
                  fullatt_block_indexes=[1]), (8, 14), 149),
}


def config(attn, size):
    t, v, _, _ = SIZES[size]
    t = dict(t)
    section, theta = t.pop("mrope_section"), t.pop("rope_theta", 1e6)
    text = dict(**t, vocab_size=512, rms_norm_eps=1e-6, max_position_embeddings=2048,
                rope_parameters={"rope_type": "default", "type": "mrope", "rope_theta": theta, "mrope_section": section},
                bos_token_id=400, eos_token_id=402, pad_token_id=400)
    vision = dict(**v, patch_size=14, temporal_patch_size=2, spatial_merge_size=2, window_size=112, in_channels=3)
    c = Qwen2_5_VLConfig(text_config=text, vision_config=vision, image_token_id=412, video_token_id=413,
                         vision_start_token_id=409, vision_end_token_id=410, tie_word_embeddings=True)
    c._attn_implementation = attn
    return c


def best(fn, reps):
    fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    ts.sort()
    return ts[len(ts) // 2]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--size", choices=sorted(SIZES), default="mid")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    out = {"torch": torch.__version__, "threads": a.threads, "size": a.size}
    (gh, gw), n_prompt = SIZES[a.size][2], SIZES[a.size][3]
    d = SIZES[a.size][0]["hidden_size"]
    n_img = gh * gw // 4
    ids = [401, 10] + [409] + [412] * n_img + [410] + [20 + (k % 300) for k in range(n_prompt - n_img - 3)]
    input_ids = torch.tensor([ids])
    pixel_values = torch.randn(gh * gw, 1176)
    grid = torch.tensor([[1, gh, gw]])
    for attn in ["eager", "sdpa"]:
        model = Qwen2_5_VLForConditionalGeneration(config(attn, a.size)).eval()
        head = waypoint_head(d)
        with torch.no_grad():
            def prefill():
                return model(input_ids=input_ids, pixel_values=pixel_values, image_grid_thw=grid, use_cache=True)
            r = {"prefill_s": best(prefill, a.reps)}
            o = prefill()
            past = o.past_key_values
            step_ids = torch.tensor([[421]])

            def decode_one():
                # A copy of the cache so every repetition decodes at the same length.
                import copy
                pk = copy.deepcopy(past)
                t = time.perf_counter()
                model(input_ids=step_ids, past_key_values=pk, use_cache=True)
                return time.perf_counter() - t
            decode_one()
            r["decode_step_s"] = sorted(decode_one() for _ in range(a.reps * 4))[a.reps * 2]

            def trajectory():
                o = model.model(input_ids=input_ids, pixel_values=pixel_values, image_grid_thw=grid, use_cache=True)
                pk = o.past_key_values
                emb = model.model.get_input_embeddings()(step_ids)
                prev = torch.zeros(1, 1, 2)
                for _ in range(10):
                    h = model.model(inputs_embeds=emb + head["enc"](prev), past_key_values=pk, use_cache=True)
                    pk = h.past_key_values
                    prev = head["dec"](h.last_hidden_state)
            r["trajectory_s"] = best(trajectory, a.reps)
        # Training step: batch 4, the prompt + 10 placeholders, teacher forcing.
        model.train()
        params = list(model.parameters()) + list(head.parameters())
        opt = torch.optim.AdamW(params, lr=1e-5, weight_decay=0.0)
        b = 4
        tids = torch.tensor([ids + [421] * 10] * b)
        pv = pixel_values.repeat(b, 1)
        grids = grid.repeat(b, 1)
        target = torch.randn(b, 10, 2) * 10

        def train_step():
            loss = teacher_forced_loss(model.model, head, tids, pv, grids, 412, target)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
        r["train_step_b4_s"] = best(train_step, max(2, a.reps // 2))
        r["train_samples_per_s"] = b / r["train_step_b4_s"]
        out[attn] = r
        print(attn, json.dumps(r), flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
