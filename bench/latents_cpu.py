"""The CPU side of the latents benchmark: transformers' VJEPA2Model encoder on random single-frame
inputs, and the random checkpoints `oxemix bench latents` times on the same weights.

    python bench/latents_cpu.py make OUT_DIR vitl|small      # writes OUT_DIR/model.safetensors + config.json
    python bench/latents_cpu.py time OUT_DIR BATCH ITERS     # times transformers on it (fp32, SDPA)

Threads: torch uses all cores unless OMP_NUM_THREADS says otherwise; give both the same.
"""
import json
import os
import resource
import sys
import time

import torch
from safetensors.torch import save_file
from transformers import VJEPA2Config, VJEPA2Model

CONFIGS = {
    "vitl": dict(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, mlp_ratio=4.0, crop_size=256),
    "small": dict(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, mlp_ratio=4.0, crop_size=256),
}


def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main():
    mode, out = sys.argv[1], sys.argv[2]
    if mode == "make":
        torch.manual_seed(0)
        cfg = VJEPA2Config(frames_per_clip=2, pred_num_hidden_layers=1, **CONFIGS[sys.argv[3]])
        model = VJEPA2Model(cfg).eval()
        os.makedirs(out, exist_ok=True)
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, os.path.join(out, "model.safetensors"))
        json.dump(cfg.to_dict(), open(os.path.join(out, "config.json"), "w"), default=str)
        return
    batch, iters = int(sys.argv[3]), int(sys.argv[4])
    cfg = VJEPA2Config.from_pretrained(out)
    model = VJEPA2Model.from_pretrained(out, attn_implementation="sdpa").eval()
    x = torch.randn(batch, 1, 3, cfg.crop_size, cfg.crop_size)
    with torch.inference_mode():
        model.encoder(pixel_values_videos=x)
        t0, c0 = time.time(), cpu()
        for _ in range(iters):
            model.encoder(pixel_values_videos=x)
        wall, c = time.time() - t0, cpu() - c0
    frames = batch * iters
    print(json.dumps({"hidden": cfg.hidden_size, "batch": batch, "frames": frames, "threads": torch.get_num_threads(),
                      "wall_s": wall, "cpu_s": c, "frames_per_s": frames / wall, "frames_per_cpu_s": frames / c}))


if __name__ == "__main__":
    main()
