"""Reference fixtures for maxv1-model's Qwen2.5-VL image preprocessing, from transformers'
PIL-backend image processor (`Qwen2VLImageProcessorPil`, transformers 5.27.1) and Pillow.

For each case: a random RGB image (uint8, committed as PNG), Pillow's BICUBIC resize of it to the
smart_resize size (uint8, committed as PNG: the exact pixels the processor feeds on), and the
processor's `pixel_values` (float32 little-endian, [N, 1176]) and `image_grid_thw`.

Usage: pip install "transformers>=5" pillow numpy && python tools/qwen_preprocess.py
(no torch needed: the PIL backend runs on numpy)
"""
import json
import pathlib

import numpy as np
from PIL import Image
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

OUT = pathlib.Path(__file__).resolve().parent.parent / "maxv1-model" / "tests" / "fixtures" / "preprocess"
OUT.mkdir(parents=True, exist_ok=True)
MEAN = [0.48145466, 0.4578275, 0.40821073]
STD = [0.26862954, 0.26130258, 0.27577711]

# (name, height, width, min_pixels, max_pixels): an upscale below min_pixels, mixed resizes in
# both directions (Pillow's pass order differs between them), sides already multiples of 28 (no
# resize), and a max_pixels-bound downscale.
CASES = [
    ("small_50x50", 50, 50, 3136, 12845056),
    ("mixed_90x130", 90, 130, 3136, 12845056),
    ("exact_56x84", 56, 84, 3136, 12845056),
    ("down_150x100", 150, 100, 3136, 12845056),
    ("tall_130x90", 130, 90, 3136, 12845056),
    ("capped_200x310", 200, 310, 3136, 3136 * 4),
]

rng = np.random.default_rng(20261213)
meta = []
for name, h, w, lo, hi in CASES:
    # Smooth-ish content plus noise, so that resampling errors show in every channel.
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([128 + 100 * np.sin(xx / 7.0), 128 + 100 * np.cos(yy / 5.0), (xx * 3 + yy * 2) % 256], -1)
    img = np.clip(base + rng.normal(0, 25, size=(h, w, 3)), 0, 255).astype(np.uint8)
    Image.fromarray(img).save(OUT / f"{name}.png")
    proc = Qwen2VLImageProcessorPil(min_pixels=lo, max_pixels=hi, image_mean=MEAN, image_std=STD)
    out = proc(images=[Image.fromarray(img)], return_tensors="np")
    pv = out["pixel_values"].astype("<f4")
    grid = out["image_grid_thw"][0].tolist()
    rh, rw = grid[1] * 14, grid[2] * 14
    resized = Image.fromarray(img).resize((rw, rh), resample=Image.BICUBIC) if (rh, rw) != (h, w) else Image.fromarray(img)
    resized.save(OUT / f"{name}.resized.png")
    pv.tofile(OUT / f"{name}.pixel_values.f32")
    meta.append({"name": name, "height": h, "width": w, "min_pixels": lo, "max_pixels": hi,
                 "resized": [rh, rw], "grid_thw": grid, "rows": pv.shape[0], "cols": pv.shape[1]})
    print(name, (h, w), "->", (rh, rw), "grid", grid, "pixel_values", pv.shape)
(OUT / "cases.json").write_text(json.dumps(meta, indent=1) + "\n")
