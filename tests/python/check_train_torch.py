"""Checks oxemix's trainer against the same model in PyTorch (trainer_torch.py): loads the
parameters and the batch that crates/train/tests/torch_reference.rs saved, computes the losses
and the gradients with torch autograd, and compares them with candle's. Prints a JSON report;
exits 1 on a mismatch.

usage: check_train_torch.py DIR   (DIR holds config.json, params/grads/batch.safetensors)
"""

import json
import os
import sys

import torch
from safetensors.torch import load_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from trainer_torch import Model  # noqa: E402

d = sys.argv[1]
cfg = json.load(open(os.path.join(d, "config.json")))
torch.manual_seed(0)
model = Model(cfg["model"])
params = load_file(os.path.join(d, "params.safetensors"))
named = model.named()
assert set(named) == set(params), (sorted(set(named) ^ set(params)))
with torch.no_grad():
    for k, v in params.items():
        assert named[k].shape == v.shape, (k, named[k].shape, v.shape)
        named[k].copy_(v)
batch = load_file(os.path.join(d, "batch.safetensors"))
batch["replicas"] = cfg["replicas"]
w = cfg["weights"]
total, action, latent, language = model.losses(batch, w.get("action", 1.0), w["latent"], w["language"])
total.backward()
grads = load_file(os.path.join(d, "grads.safetensors"))
report = {"losses": {}, "worst_gradient": None, "failures": []}
for name, got in [("total", total), ("action", action), ("latent", latent), ("language", language)]:
    want = cfg["losses"].get(name)
    if got is None or want is None:
        if (got is None) != (want is None):
            report["failures"].append(f"loss {name}: torch {got}, candle {want}")
        continue
    rel = abs(got.item() - want) / max(abs(got.item()), 1e-12)
    report["losses"][name] = {"torch": got.item(), "candle": want, "rel": rel}
    if rel > 1e-5:
        report["failures"].append(f"loss {name}: torch {got.item()} candle {want}")
worst = (0.0, None)
for k, p in named.items():
    g = p.grad
    if g is None or float(g.abs().sum()) == 0.0:
        report["failures"].append(f"{k}: no gradient in torch")
        continue
    rel = float((g - grads[k]).norm() / g.norm())
    if rel > worst[0]:
        worst = (rel, k)
    if rel > 1e-4:
        report["failures"].append(f"{k}: gradient relative error {rel:.2e}")
report["worst_gradient"] = {"parameter": worst[1], "rel": worst[0]}
report["parameters"] = len(named)
print(json.dumps(report))
sys.exit(1 if report["failures"] else 0)
