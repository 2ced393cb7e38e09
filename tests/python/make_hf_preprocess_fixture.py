"""Makes tests/fixtures/latents/hf_preprocess/: three fixed RGB images and what transformers'
VJEPA2VideoProcessor (crop 32, so short side 36; otherwise its defaults: antialiased bilinear
resize of the short side to int(crop * 256 / 224), centre crop, rescale by 1/255, ImageNet
mean/std) makes of each, for crates/latents/tests/reference.rs's `--preprocess hf` check.

usage: python tests/python/make_hf_preprocess_fixture.py   (needs transformers and torchvision)
"""

import json
import os

import numpy as np
import transformers
from safetensors.numpy import save_file
from transformers import VJEPA2VideoProcessor

out = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "fixtures", "latents", "hf_preprocess")
os.makedirs(out, exist_ok=True)
rng = np.random.default_rng(7)
tensors = {}
# Wide, tall and already square: downscaled by 5.6x, 2.0x and upscaled.
for i, (h, w) in enumerate([(200, 300), (72, 40), (30, 30)]):
    y, x = np.mgrid[0:h, 0:w]
    smooth = np.stack([128 + 100 * np.sin(x / 7.0), 128 + 100 * np.cos(y / 5.0), (x + y) % 256], -1)
    img = np.clip(smooth + rng.normal(0, 30, (h, w, 3)), 0, 255).astype(np.uint8)
    proc = VJEPA2VideoProcessor(crop_size=32)
    # One frame, repeated as the model's 2-frame tubelet would take it.
    video = np.stack([img, img])
    px = proc(videos=[video], return_tensors="np")["pixel_values_videos"][0, 0]
    tensors[f"image{i}"] = img
    tensors[f"expected{i}"] = px.astype(np.float32)
save_file(tensors, os.path.join(out, "images.safetensors"))
with open(os.path.join(out, "made_by.json"), "w") as f:
    json.dump({"transformers": transformers.__version__, "processor": "VJEPA2VideoProcessor(crop_size=32)",
               "size": proc.size.to_dict() if hasattr(proc.size, "to_dict") else dict(proc.size)}, f, indent=1)
print(json.load(open(os.path.join(out, "made_by.json"))))
