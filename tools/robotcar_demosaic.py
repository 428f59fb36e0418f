"""Reference for maxv1-data's RobotCar demosaicing: the SDK demosaics the raw GBRG stereo images
with colour-demosaicing's `demosaicing_CFA_Bayer_bilinear` (robotcar-dataset-sdk python/image.py).
Writes a small random Bayer PNG and the float RGB the SDK would compute from it.

Usage: pip install colour-demosaicing pillow && python tools/robotcar_demosaic.py
"""
import json
import pathlib

import numpy as np
from colour_demosaicing import demosaicing_CFA_Bayer_bilinear
from PIL import Image

OUT = pathlib.Path(__file__).resolve().parent.parent / "maxv1-data" / "tests" / "fixtures"
rng = np.random.default_rng(7)
raw = rng.integers(0, 256, size=(8, 10), dtype=np.uint8)
Image.fromarray(raw, mode="L").save(OUT / "robotcar_bayer_gbrg.png")
rgb = demosaicing_CFA_Bayer_bilinear(raw.astype(np.float64), "GBRG")
(OUT / "robotcar_bayer_gbrg_rgb.json").write_text(json.dumps({"height": 8, "width": 10, "rgb": rgb.tolist()}) + "\n")
print("wrote", OUT)
