"""The transformers side of bench/gpu.sh's encoder stage: HuggingFace `VJEPA2Model`'s encoder with
random weights, forward throughput per dtype and batch, on the same device and inputs of the same
shape as `gpu-bench encoder`. Prints one JSON object.

usage: python bench/gpu_torch.py [--device cuda] [--model vitl|tiny] [--dtype bf16,f32]
                                 [--batch 1,8,32,64] [--seconds 3] [--peak-tflops P]
"""

import argparse
import json
import time

import torch
import transformers
from transformers import VJEPA2Config, VJEPA2Model

# The same shapes as gpu-bench's models (crates/gpu-bench/src/models.rs).
MODELS = {
    "vitl": dict(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, mlp_ratio=4.0, crop_size=256),
    "tiny": dict(hidden_size=64, num_hidden_layers=2, num_attention_heads=4, mlp_ratio=4.0, crop_size=64),
}
DTYPES = {"bf16": torch.bfloat16, "f32": torch.float32, "f16": torch.float16}


def forward_flops(c, tubelets=1):
    """As latents::Config::forward_flops: the tubelet embedding, four projections, the MLP and two
    attention products per block (a multiply-add is two)."""
    n = (c["crop_size"] // 16) ** 2 * tubelets
    d, h = c["hidden_size"], int(c["hidden_size"] * c["mlp_ratio"])
    return 2 * n * d * 3 * 2 * 16 * 16 + c["num_hidden_layers"] * (2 * n * d * (4 * d + 2 * h) + 4 * n * n * d)


def sync(device):
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--model", default="vitl", choices=sorted(MODELS))
    ap.add_argument("--dtype", default="bf16,f32")
    ap.add_argument("--batch", default="1,8,32,64")
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--peak-tflops", type=float, default=None)
    a = ap.parse_args()
    c = MODELS[a.model]
    flops = forward_flops(c)
    s = c["crop_size"]
    runs = []
    for name in a.dtype.split(","):
        torch.manual_seed(0)
        cfg = VJEPA2Config(frames_per_clip=2, pred_num_hidden_layers=1, **c)
        cfg._attn_implementation = "sdpa"
        model = VJEPA2Model(cfg).to(device=a.device, dtype=DTYPES[name]).eval()
        for b in [int(v) for v in a.batch.split(",")]:
            try:
                x = torch.randn(b, 1, 3, s, s, device=a.device, dtype=DTYPES[name])
                with torch.inference_mode():
                    model.encoder(pixel_values_videos=x)
                    sync(a.device)
                    t0, iters = time.perf_counter(), 0
                    while iters < 2 or time.perf_counter() - t0 < a.seconds:
                        model.encoder(pixel_values_videos=x)
                        sync(a.device)
                        iters += 1
                    wall = time.perf_counter() - t0
                fps = iters * b / wall
                tflops = fps * flops / 1e12
                runs.append({"dtype": name, "batch": b, "iterations": iters, "wall_s": wall, "frames_per_s": fps,
                             "tflops": tflops,
                             "fraction_of_bf16_peak": tflops / a.peak_tflops if a.peak_tflops else None})
            except torch.OutOfMemoryError as e:  # a figure too: the next batch is still tried
                runs.append({"dtype": name, "batch": b, "error": str(e).splitlines()[0]})
                torch.cuda.empty_cache()
        del model
    print(json.dumps({
        "stage": "encoder", "device": a.device, "implementation": "transformers VJEPA2Model (sdpa)",
        "torch": torch.__version__, "torch_cuda": torch.version.cuda, "transformers": transformers.__version__,
        "threads": torch.get_num_threads(), "model": a.model, "hidden": c["hidden_size"],
        "layers": c["num_hidden_layers"], "crop": s, "tokens_per_frame": (s // 16) ** 2,
        "gflop_per_frame": flops / 1e9, "peak_bf16_tflops": a.peak_tflops, "runs": runs,
    }, indent=1))


if __name__ == "__main__":
    main()
