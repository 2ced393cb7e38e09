"""The Python side of the LeRobot-source read benchmark: lerobot's own loader reading every item
of a dataset (parquet row plus every camera frame decoded), one process.

    python bench/lerobot_read.py DATASET_DIR [pyav|torchcodec]

Prints one JSON line: items, camera frames, wall and CPU seconds.
"""
import json
import os
import resource
import sys
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402


def cpu():
    s = resource.getrusage(resource.RUSAGE_SELF)
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def main():
    root = sys.argv[1]
    backend = sys.argv[2] if len(sys.argv) > 2 else "pyav"
    t0, c0 = time.time(), cpu()
    ds = LeRobotDataset("bench/read", root=root, video_backend=backend)
    cams = len(ds.meta.video_keys)
    for i in range(len(ds)):
        ds[i]
    wall, c = time.time() - t0, cpu() - c0
    frames = len(ds) * cams
    print(json.dumps({"items": len(ds), "camera_frames": frames, "wall_s": wall, "cpu_s": c,
                      "per_s": frames / wall, "per_cpu_s": frames / c, "backend": backend}))


if __name__ == "__main__":
    main()
