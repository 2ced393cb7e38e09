"""The PyTorch side of `oxemix bench train`: full training steps (forward, backward, global-norm
clipping at 1.0, AdamW betas (0.9, 0.95)) of the same model (tests/python/trainer_torch.py,
checked against the Rust one to 1e-7) on a fixed random batch of the same shapes, with the same
number of threads.

usage: python bench/train_torch.py [--paradigm lwpi] [--current-latent] [--dim 256] [--context-dim 128] [--heads 8]
       [--depth 6] [--context-depth DEPTH] [--image-size 64] [--patch 8] [--latent-tokens 64]
       [--latent-dim 1024] [--text-len 64] [--description-len 128] [--batch 8] [--replicas 4]
       [--steps 10] [--threads N] [--device cpu|cuda]
"""

import argparse
import json
import os
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "python"))
from trainer_torch import ACTION_DIM, CHUNK, PAD, BOS, Model  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--paradigm", default="lwpi")
ap.add_argument("--current-latent", action="store_true")
for k, v in [("dim", 256), ("context-dim", 128), ("heads", 8), ("depth", 6), ("context-depth", None), ("image-size", 64),
             ("patch", 8), ("latent-tokens", 64), ("latent-dim", 1024), ("text-len", 64), ("description-len", 128),
             ("batch", 8), ("replicas", 4),
             ("steps", 10), ("threads", os.cpu_count())]:
    ap.add_argument(f"--{k}", type=int, default=v)
ap.add_argument("--device", default="cpu")
a = ap.parse_args()
# Every tensor the model and the batch make, parameters included, on the device asked for.
torch.set_default_device(a.device)
if a.context_depth is None:
    a.context_depth = a.depth
torch.set_num_threads(a.threads)
torch.manual_seed(0)
cfg = dict(paradigm=a.paradigm, dim=a.dim, context_dim=a.context_dim, heads=a.heads, depth=a.depth, context_depth=a.context_depth,
           mlp_ratio=4, image_size=a.image_size, patch=a.patch, current_latent=a.current_latent,
           latent_tokens=a.latent_tokens, latent_dim=a.latent_dim, text_len=a.text_len,
           description_len=a.description_len)
model = Model(cfg)
b, r = a.batch, a.replicas
n = b * r


def tokens(length, used, first=None):
    t = torch.full((b, length), PAD, dtype=torch.long)
    start = 0
    if first is not None:
        t[:, 0] = first
        start = 1
    t[:, start:start + used] = torch.randint(ord("a"), ord("z") + 1, (b, used))
    return t


mask = torch.zeros(b, CHUNK, ACTION_DIM)
mask[:, :, 7:] = 1
batch = {
    "replicas": r,
    "text": tokens(a.text_len, min(30, a.text_len)),
    "description": tokens(a.description_len, min(60, a.description_len - 1), BOS),
    "image": torch.rand(b, (a.image_size // a.patch) ** 2, 3 * a.patch ** 2) * 2 - 1,
    "z_cur": torch.randn(b, a.latent_tokens, a.latent_dim),
    "z_fut": torch.randn(b, a.latent_tokens, a.latent_dim),
    "has_future": torch.ones(b),
    "actions": torch.rand(b, CHUNK, ACTION_DIM) * 2 - 1,
    "mask": mask,
    "t": torch.rand(n),
    "noise": torch.randn(n, CHUNK, ACTION_DIM),
}
opt = torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.9, 0.95), eps=1e-8, weight_decay=1e-8)


def step():
    opt.zero_grad(set_to_none=True)
    total, *_ = model.losses(batch, 1.0, 1.0, 0.1)
    total.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    opt.step()
    return total.item()


first = step()  # warm-up
t0, c0 = time.perf_counter(), time.process_time()
for _ in range(a.steps):
    last = step()  # .item() waits for the device
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
print(json.dumps({
    "stage": "train", "implementation": "PyTorch (tests/python/trainer_torch.py)", "device": a.device,
    "torch": torch.__version__, "parameters": sum(p.numel() for p in model.parameters()), "config": cfg,
    "batch": b, "replicas": r, "steps": a.steps, "threads": torch.get_num_threads(), "wall_s": wall,
    "cpu_s": cpu, "steps_per_s": a.steps / wall, "samples_per_s": a.steps * b / wall,
    "first_loss": first, "last_loss": last,
}, indent=1))
