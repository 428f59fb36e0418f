"""Reference for maxv1-data's JPEG decoding (`camera_image`): small JPEGs in the layouts camera
frames come in, and the RGB Pillow decodes from each (Pillow decodes JPEG through libjpeg-turbo,
and transformers' Qwen2.5-VL processor takes PIL images). Each case is NAME.jpg and NAME.rgb.png,
the decoded values stored losslessly.

The picture is a street-like scene with sharp edges and noise (seed 3): a smooth gradient alone
would let a decoder with another IDCT or chroma upsampling round to the same bytes.

Usage: pip install pillow numpy && python tools/jpeg_reference.py
"""
import pathlib

import numpy as np
import PIL
from PIL import Image, features

OUT = pathlib.Path(__file__).resolve().parent.parent / "maxv1-data" / "tests" / "fixtures" / "jpeg"


def scene(w, h):
    rng = np.random.default_rng(3)
    y, x = np.mgrid[0:h, 0:w]
    img = np.zeros((h, w, 3), dtype=np.float64)
    img[..., 0] = 90 + 120 * (y / h)  # sky-to-road gradient
    img[..., 1] = 110 + 60 * np.sin(x / 5.0)
    img[..., 2] = 200 - 150 * (y / h)
    road = y > h * 0.55
    img[road] = [70, 70, 75]
    lane = road & (np.abs(x - w / 2 - (y - h) * 0.4) < 1.5)
    img[lane] = [250, 240, 90]
    car = (np.abs(x - w * 0.3) < w * 0.08) & (np.abs(y - h * 0.6) < h * 0.1)
    img[car] = [200, 20, 30]
    img += rng.normal(0, 12, size=img.shape)
    return Image.fromarray(np.clip(img, 0, 255).astype(np.uint8), mode="RGB")


CASES = {
    # name: (width, height, Pillow save options)
    "yuv420_odd": (61, 37, dict(quality=85, subsampling=2)),
    "yuv422": (48, 32, dict(quality=90, subsampling=1)),
    "yuv444": (40, 24, dict(quality=75, subsampling=0)),
    "progressive_420": (61, 37, dict(quality=85, subsampling=2, progressive=True)),
    "restart_420": (64, 48, dict(quality=80, subsampling=2, restart_marker_blocks=3)),
    "grey": (33, 17, dict(quality=85)),
}


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    for name, (w, h, opts) in CASES.items():
        img = scene(w, h)
        if name == "grey":
            img = img.convert("L")
        img.save(OUT / f"{name}.jpg", **opts)
        decoded = Image.open(OUT / f"{name}.jpg").convert("RGB")
        decoded.save(OUT / f"{name}.rgb.png")
    (OUT / "README.md").write_text(
        f"Written by `tools/jpeg_reference.py` with Pillow {PIL.__version__} (libjpeg-turbo "
        f"{features.version('libjpeg_turbo')}): NAME.jpg and the RGB Pillow decodes from it, as NAME.rgb.png.\n"
    )
    print("wrote", OUT)


if __name__ == "__main__":
    main()
