"""Reads `oxemix latents` output with safetensors and pyarrow alone, as docs/LATENTS.md shows.

    python tests/python/read_latents.py DATASET_DIR OFFSET

Checks that every indexed frame's row exists, that each future is OFFSET frames later in the same
episode (or null past the episode's end, never a made-up row), and that the future row holds the
same latent as that later frame's own row. Prints "ok <rows> <tokens> <hidden>".
"""
import json
import os
import sys

import numpy as np
import pyarrow.parquet as pq
from safetensors.numpy import load_file


def main():
    root = os.path.join(sys.argv[1], "latents")
    offset = int(sys.argv[2])
    meta = json.load(open(os.path.join(root, "meta.json")))
    index = pq.read_table(os.path.join(root, "index.parquet")).to_pylist()
    shards = {}

    def latent(shard, row):
        if shard not in shards:
            shards[shard] = load_file(os.path.join(root, f"shard-{shard:05d}.safetensors"))["latents"]
        return shards[shard][row]

    by_frame = {(r["episode_index"], r["frame_index"]): r for r in index}
    lengths = {}
    for r in index:
        lengths[r["episode_index"]] = max(lengths.get(r["episode_index"], 0), r["frame_index"] + 1)
    for r in index:
        z = latent(r["shard"], r["row"])
        assert z.shape == (meta["tokens_per_frame"], meta["hidden"]), z.shape
        assert np.isfinite(z).all()
        t, e = r["frame_index"], r["episode_index"]
        if t + offset < lengths[e]:
            assert r["future_frame_index"] == t + offset, r
            later = by_frame[(e, t + offset)]
            assert np.array_equal(latent(r["future_shard"], r["future_row"]), latent(later["shard"], later["row"]))
        else:
            assert r["future_frame_index"] is None and r["future_row"] is None, r
    print("ok", len(index), meta["tokens_per_frame"], meta["hidden"])


if __name__ == "__main__":
    main()
