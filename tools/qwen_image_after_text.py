"""The Max-V1 user turn with the image after the prompt text (maxv1's `image_position =
"after_text"`), as transformers renders and positions it, for maxv1-model/tests/image_position.rs.

For two prompts of different lengths, the tiny tokenizer of tests/fixtures/tokenizer and the
112x168 image of tests/fixtures/tiny/image.png: the chat template's text with the content
[text, image], the input ids with the image pad expanded, and `get_rope_index`'s 3-D positions
and rope delta (on the `tied` checkpoint of tools/qwen_tiny_reference.py). Writes
maxv1-model/tests/fixtures/tiny/image_after_text.json.

Usage: pip install torch "transformers>=5" pillow && python tools/qwen_image_after_text.py
"""
import json
import pathlib

import torch
from PIL import Image
from transformers import PreTrainedTokenizerFast, Qwen2_5_VLForConditionalGeneration
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

ROOT = pathlib.Path(__file__).resolve().parent.parent / "maxv1-model" / "tests" / "fixtures"
TOK = ROOT / "tokenizer"
PROMPTS = ["You want follow the road. Every 0.5s",
           "You are given a description of the current scene: Intersection, turn left, parked cars. You want ."]

tok = PreTrainedTokenizerFast(tokenizer_file=str(TOK / "tokenizer.json"), eos_token="<|im_end|>", pad_token="<|endoftext|>")
tok.chat_template = json.loads((TOK / "tokenizer_config.json").read_text())["chat_template"]
pad = tok.convert_tokens_to_ids("<|image_pad|>")
image = Image.open(ROOT / "tiny" / "image.png").convert("RGB")
grid = Qwen2VLImageProcessorPil(min_pixels=3136, max_pixels=12845056)(images=[image], return_tensors="pt")["image_grid_thw"]
model = Qwen2_5_VLForConditionalGeneration.from_pretrained(ROOT / "tiny" / "tied", dtype=torch.float32).eval()

cases = []
for prompt in PROMPTS:
    messages = [{"role": "user", "content": [{"type": "text", "text": prompt}, {"type": "image"}]}]
    text = tok.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
    expanded = text.replace("<|image_pad|>", "<|image_pad|>" * (int(grid.prod()) // 4))
    ids = torch.tensor([tok(expanded, add_special_tokens=False)["input_ids"]])
    mm = (ids == pad).long()
    with torch.no_grad():
        pos, delta = model.model.get_rope_index(ids, mm, image_grid_thw=grid, attention_mask=torch.ones_like(ids))
    cases.append({"prompt": prompt, "text": text, "input_ids": ids[0].tolist(),
                  "position_ids": pos[:, 0].tolist(), "rope_delta": int(delta.reshape(-1)[0])})
out = ROOT / "tiny" / "image_after_text.json"
out.write_text(json.dumps({"image_grid_thw": grid[0].tolist(), "cases": cases}) + "\n")
print(f"wrote {out}")
