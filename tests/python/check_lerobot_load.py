"""Loads datasets written by oxemix with the real lerobot package and checks every item.

Usage: check_lerobot_load.py DATASET_DIR [DATASET_DIR ...]

Each DATASET_DIR may hold `oxemix_expected.json` (written by the Rust test beside the dataset,
outside meta/) with sampled frames: their action values, task and raw camera pixels. The check:
  * LeRobotDataset(repo_id, root=...) loads offline and len() equals total_frames;
  * every item decodes, with every camera as a (3, H, W) tensor and the task and every string
    feature (the action descriptions of `oxemix verbalize`) as a string;
  * sampled frames hold the expected action and task, and each camera frame is closer to the
    original frame than to its neighbours (so no frame is shifted), within codec tolerance;
  * a delta_timestamps chunk of 16 future actions has shape (16, D) with padding at the end;
  * the same with the torchcodec backend, when it imports.
Exits non-zero with a message naming the dataset on the first failure.
"""
import json
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402


def fail(root, msg):
    print(f"FAIL {root}: {msg}", file=sys.stderr)
    sys.exit(1)


def check(root, backend):
    info = json.load(open(os.path.join(root, "meta", "info.json")))
    fps = info["fps"]
    ds = LeRobotDataset("oxemix/test", root=root, video_backend=backend)
    if len(ds) != info["total_frames"]:
        fail(root, f"len {len(ds)} != total_frames {info['total_frames']}")
    cams = [k for k, v in info["features"].items() if v["dtype"] == "video"]
    strings = [k for k, v in info["features"].items() if v["dtype"] == "string"]
    for i in range(len(ds)):
        item = ds[i]
        if int(item["index"]) != i:
            fail(root, f"item {i} has index {int(item['index'])}")
        if not isinstance(item["task"], str):
            fail(root, f"item {i}: task is {type(item['task'])}, not str")
        for k in strings:
            if not isinstance(item[k], str):
                fail(root, f"item {i}: {k} is {type(item[k])}, not str")
        for c in cams:
            h, w, _ = info["features"][c]["shape"]
            if tuple(item[c].shape) != (3, h, w):
                fail(root, f"item {i} camera {c}: shape {tuple(item[c].shape)}")
    expected_path = os.path.join(root, "..", os.path.basename(root) + ".expected.json")
    if os.path.exists(expected_path):
        expected = json.load(open(expected_path))
        raw = open(os.path.join(os.path.dirname(expected_path), expected["pixels"]), "rb").read()
        for s in expected["samples"]:
            item = ds[s["index"]]
            if item["task"] != s["task"]:
                fail(root, f"item {s['index']}: task {item['task']!r} != {s['task']!r}")
            got = item["action"].numpy()
            if not np.array_equal(got, np.array(s["action"], dtype=np.float32)):
                fail(root, f"item {s['index']}: action {got} != {s['action']}")
            for c, frames in s["cameras"].items():
                h, w, _ = info["features"][c]["shape"]
                decoded = (item[c].numpy().transpose(1, 2, 0) * 255.0).astype(np.float64)
                errs = []
                for off in frames:
                    ref = np.frombuffer(raw, dtype=np.uint8, count=h * w * 3, offset=off).reshape(h, w, 3)
                    errs.append(np.abs(decoded - ref).mean())
                # frames = [this frame, neighbours...]: this one must be closest and within tolerance.
                if errs[0] > 10.0 or any(e <= errs[0] for e in errs[1:]):
                    fail(root, f"item {s['index']} camera {c}: mean abs errors {errs}")
    n_act = info["features"]["action"]["shape"][0]
    chunk = LeRobotDataset(
        "oxemix/test",
        root=root,
        video_backend=backend,
        delta_timestamps={"action": [t / fps for t in range(16)]},
    )
    last = chunk[len(chunk) - 1]
    if tuple(last["action"].shape) != (16, n_act):
        fail(root, f"action chunk shape {tuple(last['action'].shape)}")
    if not bool(last["action_is_pad"][1:].all()) or bool(last["action_is_pad"][0]):
        fail(root, "the last frame's chunk should be padded after its first step")
    first = chunk[0]
    if not torch.equal(first["action"][1], ds[1]["action"]):
        fail(root, "chunk step 1 of frame 0 is not frame 1's action")


def main():
    backends = ["pyav"]
    try:
        import torchcodec.decoders  # noqa: F401

        backends.append("torchcodec")
    except Exception as e:  # torchcodec needs FFmpeg's shared libraries
        print(f"torchcodec unavailable ({e}); checking with pyav only", file=sys.stderr)
    for root in sys.argv[1:]:
        for backend in backends:
            check(root, backend)
        print(f"ok {root} ({', '.join(backends)})")


if __name__ == "__main__":
    main()
