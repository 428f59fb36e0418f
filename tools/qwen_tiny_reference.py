"""Tiny random-weight Qwen2.5-VL checkpoints and reference tensors from transformers, for the
parity tests of maxv1-model's backbone.

Two checkpoints, both bf16 (real checkpoints are bf16; the reference runs them upcast to f32):
- `tied/`: nested transformers-5.x config.json, tied lm_head, one safetensors file;
- `untied/`: flat hub-style config.json, separate lm_head, sharded with model.safetensors.index.json.
Both use the tiny Qwen2-style tokenizer of tests/fixtures/tokenizer (tools/qwen_tokenizer.py),
vision depth 4 with full attention in blocks 1 and 3 and several windows, LLM 2 layers with GQA.

For each, `reference.safetensors` holds, from a fresh f32 load (eager attention): input_ids,
mm_token_type_ids, image_grid_thw, position_ids [3, 1, L], rope_deltas, window_index,
cu_window_seqlens, the vision output [M, D], every decoder hidden state, logits [L, V] and 8
greedy tokens. The image is tests/fixtures/tiny/image.png (112x168: no resize; pixel_values are
the processor's, checked separately by tests/preprocess_parity.rs).

Usage: pip install torch "transformers>=5" safetensors pillow && python tools/qwen_tiny_reference.py
"""
import json
import pathlib
import shutil

import numpy as np
import torch
from PIL import Image
from safetensors.numpy import save_file
from transformers import PreTrainedTokenizerFast, Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil
from transformers.vision_utils import get_vision_window_index

from qwen_random import reinit

ROOT = pathlib.Path(__file__).resolve().parent.parent / "maxv1-model" / "tests" / "fixtures"
OUT = ROOT / "tiny"
TOK = ROOT / "tokenizer"
torch.manual_seed(0)
rng = np.random.default_rng(3)

tok = PreTrainedTokenizerFast(tokenizer_file=str(TOK / "tokenizer.json"), eos_token="<|im_end|>", pad_token="<|endoftext|>")
tok.chat_template = json.loads((TOK / "tokenizer_config.json").read_text())["chat_template"]
ids = {t: tok.convert_tokens_to_ids(t) for t in ["<|image_pad|>", "<|video_pad|>", "<|vision_start|>", "<|vision_end|>", "<|im_end|>", "<|endoftext|>"]}


def config(tied):
    return Qwen2_5_VLConfig(
        text_config=dict(hidden_size=128, num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2,
                         intermediate_size=256, vocab_size=512, rms_norm_eps=1e-6, max_position_embeddings=2048,
                         rope_parameters={"rope_type": "default", "type": "mrope", "mrope_section": [4, 6, 6], "rope_theta": 1e6},
                         bos_token_id=ids["<|endoftext|>"], eos_token_id=ids["<|im_end|>"], pad_token_id=ids["<|endoftext|>"]),
        vision_config=dict(depth=4, hidden_size=64, num_heads=4, intermediate_size=96, out_hidden_size=128,
                           fullatt_block_indexes=[1, 3], window_size=112, patch_size=14, spatial_merge_size=2,
                           temporal_patch_size=2, in_channels=3, tokens_per_second=2),
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=tied,
    )


def flat_config(nested):
    # The hub layout: text keys at the top, rope_scaling + rope_theta, torch_dtype.
    flat = {k: v for k, v in nested.items() if k != "text_config"}
    text = dict(nested["text_config"])
    rope = text.pop("rope_parameters")
    flat.update({k: v for k, v in text.items() if k not in ("model_type", "dtype", "layer_types")})
    flat["rope_theta"] = rope["rope_theta"]
    flat["rope_scaling"] = {"type": "mrope", "mrope_section": rope["mrope_section"]}
    flat["torch_dtype"] = flat.pop("dtype", "bfloat16")
    vis = dict(flat["vision_config"])
    vis["in_chans"] = vis.pop("in_channels", 3)
    flat["vision_config"] = vis
    return flat


OUT.mkdir(parents=True, exist_ok=True)
yy, xx = np.mgrid[0:112, 0:168]
img = np.clip(np.stack([128 + 90 * np.sin(xx / 9.0), 128 + 90 * np.cos(yy / 6.0), (xx + 2 * yy) % 256], -1)
              + rng.normal(0, 20, size=(112, 168, 3)), 0, 255).astype(np.uint8)
Image.fromarray(img).save(OUT / "image.png")
proc = Qwen2VLImageProcessorPil(min_pixels=3136, max_pixels=12845056)
vis_in = proc(images=[Image.fromarray(img)], return_tensors="np")
grid = vis_in["image_grid_thw"]
messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "You want follow the road. Every 0.5s"}]}]
text = tok.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
n_img = int(np.prod(grid[0])) // 4
text = text.replace("<|image_pad|>", "<|image_pad|>" * n_img)
input_ids = torch.tensor([tok(text, add_special_tokens=False)["input_ids"]])
mm = (input_ids == ids["<|image_pad|>"]).long()

for name, tied, shard in [("tied", True, None), ("untied", False, "400KB")]:
    d = OUT / name
    if d.exists():
        shutil.rmtree(d)
    model = Qwen2_5_VLForConditionalGeneration._from_config(config(tied), attn_implementation="eager")
    reinit(model)
    model.to(torch.bfloat16).save_pretrained(d, max_shard_size=shard) if shard else model.to(torch.bfloat16).save_pretrained(d)
    # A checkpoint folder ships its tokenizer and image-processor settings too.
    for f in ["tokenizer.json", "tokenizer_config.json"]:
        shutil.copy(TOK / f, d / f)
    (d / "preprocessor_config.json").write_text(json.dumps({"min_pixels": 3136, "max_pixels": 12845056, "patch_size": 14,
                                                         "merge_size": 2, "temporal_patch_size": 2}) + "\n")
    if name == "untied":
        nested = json.loads((d / "config.json").read_text())
        (d / "config.json").write_text(json.dumps(flat_config(nested), indent=2) + "\n")
    ref = Qwen2_5_VLForConditionalGeneration.from_pretrained(d, dtype=torch.float32, attn_implementation="eager").eval()
    inputs = dict(input_ids=input_ids, attention_mask=torch.ones_like(input_ids), mm_token_type_ids=mm,
                  pixel_values=torch.from_numpy(vis_in["pixel_values"]), image_grid_thw=torch.from_numpy(grid))
    with torch.no_grad():
        out = ref(**inputs, output_hidden_states=True)
        feats = ref.model.get_image_features(inputs["pixel_values"], inputs["image_grid_thw"])
        feats = getattr(feats, "pooler_output", feats)
        vision = torch.cat(list(feats), 0) if isinstance(feats, (list, tuple)) else feats
        v = ref.model.visual
        window_index, cu_w = get_vision_window_index(inputs["image_grid_thw"], spatial_merge_size=v.spatial_merge_size,
                                                     window_size=v.window_size, patch_size=v.patch_size)
        pos, deltas = ref.model.get_rope_index(input_ids, mm, image_grid_thw=inputs["image_grid_thw"],
                                               attention_mask=inputs["attention_mask"])
        gen = ref.generate(**inputs, max_new_tokens=8, do_sample=False)[0, input_ids.shape[1]:]
    dump = {
        "input_ids": input_ids[0].numpy().astype(np.int64),
        "mm_token_type_ids": mm[0].numpy().astype(np.int64),
        "image_grid_thw": grid.astype(np.int64),
        "position_ids": pos.numpy().astype(np.int64),
        "rope_deltas": deltas.numpy().astype(np.int64).reshape(-1),
        "window_index": window_index.numpy().astype(np.int64),
        "cu_window_seqlens": np.asarray(cu_w, dtype=np.int64),
        "vision_output": vision.float().numpy(),
        "logits": out.logits[0].float().numpy(),
        "generated": gen.numpy().astype(np.int64),
    }
    for i, h in enumerate(out.hidden_states):
        dump[f"hidden_states.{i}"] = h[0].float().numpy()
    save_file(dump, str(d / "reference.safetensors"))
    print(name, "tokens", input_ids.shape[1], "image tokens", n_img, "grid", grid.tolist(), "logit max", float(out.logits.abs().max()),
          "generated", gen.tolist(), "files", sorted(p.name for p in d.iterdir()))
