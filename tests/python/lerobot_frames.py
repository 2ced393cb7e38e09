"""What lerobot returns for every frame of a dataset, and two such dumps compared.

    lerobot_frames.py dump DATASET_DIR OUT.npz
    lerobot_frames.py compare SOURCE.npz CONVERTED.npz MIN_PSNR_DB
    lerobot_frames.py --serve     ({"args": [the arguments above], "hf_home": DIR} a line on
                                   stdin; one JSON line back each, {"ok": result} or {"error":
                                   message}: the tests pay for importing torch and lerobot once)

`dump` loads the dataset with this interpreter's lerobot (LeRobotDataset(repo_id, root=...),
offline, as its docs show; any release from 0.3 on) and saves, for every item in order, each
numeric feature's values, each camera's frame as uint8 HWC pixels, and the task. `compare` says
whether a conversion kept what lerobot reads: the same items, every numeric value and task
exactly equal (the dtype included), and every camera frame within MIN_PSNR_DB of the source's
(equal frames count as infinite). It prints the lowest PSNR per camera as JSON and exits 1 with
the first difference.
"""
import json
import math
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402


def dump(root, out):
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ModuleNotFoundError:
        from lerobot.common.datasets.lerobot_dataset import LeRobotDataset
    ds = LeRobotDataset("oxemix/frames", root=root)
    info = json.load(open(os.path.join(root, "meta", "info.json")))
    cameras = [k for k, v in info["features"].items() if v["dtype"] in ("video", "image")]
    numeric = [k for k, v in info["features"].items() if v["dtype"] not in ("video", "image", "string")]
    arrays = {f"num/{k}": [] for k in numeric}
    arrays.update({f"cam/{k}": [] for k in cameras})
    tasks = []
    for i in range(len(ds)):
        item = ds[i]
        for k in numeric:
            arrays[f"num/{k}"].append(item[k].numpy())
        for k in cameras:
            chw = item[k].numpy()
            arrays[f"cam/{k}"].append(np.round(np.clip(chw, 0, 1) * 255).astype(np.uint8).transpose(1, 2, 0))
        tasks.append(item["task"])
    stacked = {k: np.stack(v) for k, v in arrays.items()}
    np.savez(out, tasks=np.array(tasks), **stacked)
    return {"frames": len(ds), "numeric": numeric, "cameras": cameras}


def psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return math.inf if mse == 0 else 10 * math.log10(255.0**2 / mse)


def compare(source, converted, min_psnr):
    a, b = np.load(source), np.load(converted)

    def fail(msg):
        raise Differs(msg)

    if list(a["tasks"]) != list(b["tasks"]):
        fail("the tasks differ")
    lowest = {}
    for key in a.files:
        if key == "tasks":
            continue
        if key not in b.files:
            fail(f"{key[4:]}: not in the converted dataset")
        x, y = a[key], b[key]
        if x.shape != y.shape:
            fail(f"{key[4:]}: shape {y.shape}, the source's {x.shape}")
        if key.startswith("num/"):
            if x.dtype != y.dtype:
                fail(f"{key[4:]}: dtype {y.dtype}, the source's {x.dtype}")
            bad = np.argwhere(x != y)
            if len(bad):
                fail(f"{key[4:]}: item {bad[0][0]} is {y[tuple(bad[0])]}, the source's {x[tuple(bad[0])]}")
        else:
            scores = [psnr(x[i], y[i]) for i in range(len(x))]
            lowest[key[4:]] = min(scores)
            worst = int(np.argmin(scores))
            if scores[worst] < min_psnr:
                fail(f"{key[4:]}: item {worst} at {scores[worst]:.1f} dB, below {min_psnr} dB")
    return {k: (None if math.isinf(v) else round(v, 2)) for k, v in lowest.items()}


class Differs(Exception):
    """The converted dataset is not what lerobot read from the source."""


def run(args):
    if args[0] == "dump":
        return dump(args[1], args[2])
    return compare(args[1], args[2], float(args[3]))


if __name__ == "__main__":
    if sys.argv[1] == "--serve":
        from serve_requests import serve

        def answer(request):
            try:
                return {"ok": run(request["args"])}
            except Exception as e:  # noqa: BLE001 - the test shows it
                return {"error": f"{type(e).__name__}: {e}"}

        serve(answer)
    else:
        try:
            print(json.dumps(run(sys.argv[1:])))
        except Differs as e:
            print(e, file=sys.stderr)
            sys.exit(1)
