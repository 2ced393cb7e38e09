"""One loader configuration on a corpus dataset: the Python side of bench/run_loader.sh.

    python bench/python_loader.py CORPUS DATASET oxemix THREADS WORKERS BATCHES
    python bench/python_loader.py CORPUS DATASET oxemix-batched THREADS WORKERS BATCHES
    python bench/python_loader.py CORPUS DATASET lerobot BACKEND WORKERS BATCHES

Both read every camera of DATASET (CORPUS/DATASET, a LeRobot v3.0 dataset of the corpus) with
the 16-step action chunk from each frame (lerobot: `delta_timestamps` on `action`; oxemix: its
`action`, `mask.action` and `action_is_pad`), frames drawn at random, batches of 32 collated by
a torch DataLoader with WORKERS workers. oxemix: `oxemix.torch.CorpusStream` with THREADS
loader threads a process (oxemix-batched: the batches stacked by the loader, `batch_size=32`,
and the DataLoader's `batch_size=None`); lerobot: `LeRobotDataset` with the video BACKEND (pyav or
torchcodec), `shuffle=True`. One batch is read before the clock starts (workers started, files
opened); then BATCHES batches. Prints one JSON line: samples, wall and CPU seconds (this process
and its workers), samples/s, samples per CPU-second and the peak resident memory (this process's
plus its largest worker's, MiB).
"""
import json
import os
import resource
import sys
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")
import torch  # noqa: E402

BATCH = 32


def cpu():
    s = resource.getrusage(resource.RUSAGE_SELF)
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def main():
    corpus, dataset, kind, how, workers, batches = sys.argv[1:7]
    workers, batches = int(workers), int(batches)
    root = os.path.join(corpus, dataset)
    info = json.load(open(os.path.join(root, "meta", "info.json")))
    cams = sorted(k for k, v in info["features"].items() if v["dtype"] == "video")
    fps = info["fps"]
    if kind == "oxemix":
        from oxemix.torch import CorpusStream

        data = CorpusStream(corpus, seed=0, cameras=cams, threads=int(how), prefetch=2 * BATCH)
        loader = torch.utils.data.DataLoader(data, batch_size=BATCH, num_workers=workers)
    elif kind == "oxemix-batched":
        from oxemix.torch import CorpusStream

        data = CorpusStream(corpus, seed=0, cameras=cams, threads=int(how), prefetch=2 * BATCH,
                            batch_size=BATCH)
        loader = torch.utils.data.DataLoader(data, batch_size=None, num_workers=workers)
    else:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        data = LeRobotDataset(f"bench/{dataset}", root=root, video_backend=how,
                              delta_timestamps={"action": [k / fps for k in range(16)]})
        loader = torch.utils.data.DataLoader(data, batch_size=BATCH, num_workers=workers,
                                             shuffle=True)
    it = iter(loader)
    first = next(it)
    shapes = {k: tuple(v.shape) for k, v in first.items() if hasattr(v, "shape") and v.ndim > 1}
    t0, c0 = time.perf_counter(), cpu()
    for _ in range(batches):
        next(it)
    wall = time.perf_counter() - t0
    del it  # the workers exit, so their CPU time is counted
    c1 = cpu()
    n = batches * BATCH
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rss += resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    print(json.dumps({
        "loader": kind, "how": how, "workers": workers, "cameras": cams, "shapes": shapes,
        "samples": n, "wall_s": round(wall, 3), "cpu_s": round(c1 - c0, 3),
        "samples_per_s": round(n / wall, 1), "samples_per_cpu_s": round(n / (c1 - c0), 1),
        "peak_rss_mib": round(rss / 1024, 1),
    }))


if __name__ == "__main__":
    main()
