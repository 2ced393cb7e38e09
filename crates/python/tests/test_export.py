"""`oxemix export`'s outputs read by the readers on the other side.

- `--to lerobot-v2.1`: lerobot 0.3.3 (the last lerobot that reads v2.1, what openpi and
  Isaac-GR00T pin) loads every exported dataset, and every frame it returns, with a window of
  future actions as a policy asks for them, equals what lerobot 0.6.1 returns for the same frame
  of the v3.0 corpus: actions, states, masks, descriptions, images and decoded video frames. Its
  statistics, which it aggregates from episodes_stats.jsonl, equal 0.6.1's from stats.json.
- `--to openpi-stats`: each norm_stats.json has openpi's layout, and its numbers are those of the
  data as lerobot 0.6.1 reads it (mean and std exactly, q01/q99 the trainer's own range).

lerobot 0.3.3 runs in its own virtualenv (scripts/setup-lerobot-v21), named by
$OXEMIX_LEROBOT_V21_PYTHON, which scripts/test-python sets."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from conftest import run

WINDOW = 4

READ_V21 = r"""
import json, sys
import numpy as np
import torch
import lerobot
from lerobot.datasets.lerobot_dataset import LeRobotDataset, CODEBASE_VERSION
assert CODEBASE_VERSION == "v2.1", CODEBASE_VERSION
root, out, window = sys.argv[1], sys.argv[2], int(sys.argv[3])
probe = LeRobotDataset("export/probe", root=root)
fps = probe.fps
ds = LeRobotDataset("export/probe", root=root,
                    delta_timestamps={"action": [i / fps for i in range(window)]})
arrays, strings = {}, {}
for i in range(len(ds)):
    item = ds[i]
    for k, v in item.items():
        if isinstance(v, torch.Tensor):
            arrays.setdefault(k, []).append(v.numpy())
        else:
            strings.setdefault(k, []).append(v)
np.savez(out, **{k: np.stack(v) for k, v in arrays.items()})
stats = {k: {s: np.asarray(x).tolist() for s, x in v.items()} for k, v in ds.meta.stats.items()}
json.dump({"strings": strings, "stats": stats, "version": ds.meta.info["codebase_version"],
           "lerobot": lerobot.__version__ if hasattr(lerobot, "__version__") else None},
          open(out + ".json", "w"))
"""


def v21_python():
    py = os.environ.get("OXEMIX_LEROBOT_V21_PYTHON")
    if not py:
        pytest.fail("OXEMIX_LEROBOT_V21_PYTHON is not set: run scripts/test-python, or set it to "
                    "the python scripts/setup-lerobot-v21 prints")
    return py


def corpus_datasets(corpus):
    m = json.loads((corpus / "oxemix.json").read_text())
    return [d for d in m["datasets"] if d["path"] is not None]


@pytest.fixture(scope="module")
def v21(corpus_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "v21"
    run("export", corpus_dir, "--to", "lerobot-v2.1", "--out", out, "--progress", "off")
    return out


def read_with_0_3_3(root, tmp):
    out = str(tmp / f"{root.name}.npz")
    done = subprocess.run([v21_python(), "-c", READ_V21, str(root), out, str(WINDOW)],
                          capture_output=True, text=True, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert done.returncode == 0, done.stderr
    meta = json.loads(Path(out + ".json").read_text())
    return dict(np.load(out)), meta


def read_with_0_6_1(root):
    probe = LeRobotDataset("corpus/probe", root=root)
    ds = LeRobotDataset("corpus/probe", root=root,
                        delta_timestamps={"action": [i / probe.fps for i in range(WINDOW)]})
    arrays, strings = {}, {}
    for i in range(len(ds)):
        for k, v in ds[i].items():
            if isinstance(v, torch.Tensor):
                arrays.setdefault(k, []).append(v.numpy())
            else:
                strings.setdefault(k, []).append(v)
    return {k: np.stack(v) for k, v in arrays.items()}, strings, ds.meta.stats


def test_lerobot_0_3_3_loads_the_export_frame_for_frame_as_0_6_1_loads_the_corpus(
        corpus_dir, v21, tmp_path):
    datasets = corpus_datasets(corpus_dir)
    assert datasets
    for d in datasets:
        theirs, meta = read_with_0_3_3(v21 / d["name"], tmp_path)
        assert meta["version"] == "v2.1"
        ours, strings, stats = read_with_0_6_1(corpus_dir / d["path"])
        # Every key either reader returns (0.6.1 adds nothing 0.3.3 lacks but its own index
        # bookkeeping), every frame, bit for bit: the video packets are the corpus's, decoded
        # by the same decoder.
        assert set(ours) == set(theirs), (d["name"], set(ours) ^ set(theirs))
        cameras = [k for k in ours if k.startswith("observation.images.")]
        assert cameras, d["name"]
        for k in ours:
            assert ours[k].shape == theirs[k].shape, (d["name"], k)
            assert np.array_equal(ours[k], theirs[k]), (d["name"], k)
        assert "action_is_pad" in ours and ours["action_is_pad"].any(), d["name"]
        assert strings == meta["strings"], d["name"]
        assert "annotation.action_text" in strings, d["name"]
        # 0.3.3 aggregates its statistics from episodes_stats.jsonl; 0.6.1 reads stats.json.
        for key, s in meta["stats"].items():
            for stat in ("min", "max", "mean", "std"):
                want = np.asarray(stats[key][stat], dtype=np.float64)
                got = np.asarray(s[stat], dtype=np.float64)
                assert got.shape == want.shape, (d["name"], key, stat)
                assert np.allclose(got, want, rtol=1e-5, atol=1e-6), (d["name"], key, stat)


def test_openpi_norm_stats_are_the_data_s(corpus_dir, tmp_path):
    out = tmp_path / "assets"
    run("export", corpus_dir, "--to", "openpi-stats", "--out", out)
    for d in corpus_datasets(corpus_dir):
        # openpi's normalize.load reads <assets>/<asset_id>/norm_stats.json.
        stats = json.loads((out / d["name"] / "norm_stats.json").read_text())
        assert list(stats) == ["norm_stats"]
        assert set(stats["norm_stats"]) == {"actions", "state"}
        for key, s in stats["norm_stats"].items():
            assert list(s) == ["mean", "std", "q01", "q99"], key
            assert all(np.isfinite(np.asarray(v)).all() for v in s.values()), key
        ds = LeRobotDataset("corpus/probe", root=corpus_dir / d["path"])
        data = ds.hf_dataset.with_format("numpy")
        action = np.stack(data["action"]).astype(np.float64)
        mask = np.stack(data["mask.action"]) != 0
        state = np.stack(data["observation.state"]).astype(np.float64)
        a = stats["norm_stats"]["actions"]
        for slot in range(action.shape[1]):
            values = action[mask[:, slot], slot]
            if values.size == 0:
                # An unfilled slot: identity statistics, its zero padding normalised to 0.
                assert (a["mean"][slot], a["std"][slot], a["q01"][slot], a["q99"][slot]) == \
                       (0.0, 1.0, -1.0, 1.0)
                continue
            assert np.isclose(a["mean"][slot], values.mean(), rtol=1e-9, atol=1e-12)
            assert np.isclose(a["std"][slot], values.std(), rtol=1e-6, atol=1e-9)
            span = values.max() - values.min()
            assert abs(a["q01"][slot] - np.quantile(values, 0.01)) <= 6.2e-5 * span + 1e-12
            assert abs(a["q99"][slot] - np.quantile(values, 0.99)) <= 6.2e-5 * span + 1e-12
        s = stats["norm_stats"]["state"]
        assert np.allclose(s["mean"], state.mean(axis=0), rtol=1e-9, atol=1e-12)
        assert np.allclose(s["std"], state.std(axis=0), rtol=1e-6, atol=1e-9)
