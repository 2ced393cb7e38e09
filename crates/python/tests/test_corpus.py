"""oxemix.Corpus read against the real readers: every field of a sample as lerobot 0.6.1 reads
the same frame, the latents as the shards hold them, the sampling frequencies as the corpus's
probabilities say, and the PyTorch datasets."""

import json
import math
from collections import Counter

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from safetensors.torch import load_file

import oxemix
from oxemix.torch import CorpusFrames, CorpusStream

CHUNK = 16


def manifest(corpus_dir):
    return json.loads((corpus_dir / "oxemix.json").read_text())


def frames_to_check(episodes):
    """Per episode: its first frames, one in the middle and the last CHUNK + 1 (where the chunk
    runs past the end), for the first three episodes."""
    out = []
    for e in episodes[:3]:
        n = e["length"]
        picks = {0, 1, n // 2, *range(max(0, n - CHUNK - 1), n)}
        out += [(e, f) for f in sorted(picks) if 0 <= f < n]
    return out


def test_the_corpus_describes_itself_as_oxemix_json_does(corpus_dir):
    m = manifest(corpus_dir)
    c = oxemix.Corpus(corpus_dir)
    listed = [d for d in m["datasets"] if d["path"] is not None]
    assert [d["name"] for d in c.datasets] == [d["name"] for d in listed]
    for got, want in zip(c.datasets, listed):
        assert got["frames"] == want["frames"] and got["episodes"] == want["episodes"]
        assert got["probability"] == want["probability"]
        assert sum(e["length"] for e in c.episodes(got["name"])) == want["frames"]
    assert len(c) == sum(d["frames"] for d in listed)
    assert c.stats["names"] == m["stats"]["action"]["names"]
    assert c.manifest_hash == m["manifest_hash"]
    assert c.normalization is None
    starts = [d["start"] for d in c.datasets]
    assert starts == [sum(d["frames"] for d in listed[:i]) for i in range(len(listed))]


def test_every_field_of_a_sample_is_what_lerobot_reads(corpus_dir):
    c = oxemix.Corpus(corpus_dir)
    worst = 0.0
    for d in c.datasets:
        root = corpus_dir / d["name"]
        fps = d["fps"]
        deltas = [k / fps for k in range(CHUNK)]
        ld = LeRobotDataset(f"oxemix/{d['name']}", root=root, video_backend="pyav",
                            delta_timestamps={"action": deltas, "mask.action": deltas})
        info = json.loads((root / "meta/info.json").read_text())
        strings = [k for k, v in info["features"].items() if v["dtype"] == "string"]
        for e, f in frames_to_check(c.episodes(d["name"])):
            s = c.sample(d["name"], e["episode_index"], f)
            i = s["index"] - d["start"]
            want = ld[i]
            where = f"{d['name']} episode {e['episode_index']} frame {f}"
            assert int(want["episode_index"]) == e["episode_index"], where
            assert int(want["frame_index"]) == f == s["frame_index"], where
            assert s["timestamp"] == pytest.approx(float(want["timestamp"]), abs=1e-4), where
            assert s["task"] == want["task"], where
            for k in strings:
                assert s[k] == want[k], (where, k)
            assert s["action"].dtype == np.float32
            np.testing.assert_array_equal(s["action"], want["action"].numpy(), err_msg=where)
            np.testing.assert_array_equal(s["mask.action"], want["mask.action"].numpy(),
                                          err_msg=where)
            np.testing.assert_array_equal(s["action_is_pad"], want["action_is_pad"].numpy(),
                                          err_msg=where)
            np.testing.assert_array_equal(s["action_is_pad"], want["mask.action_is_pad"].numpy(),
                                          err_msg=where)
            for cam in c.cameras:
                theirs = (want[cam].numpy().transpose(1, 2, 0) * 255.0).round()
                ours = s[cam].astype(np.float64)
                assert ours.shape == theirs.shape, (where, cam)
                err = np.abs(ours - theirs)
                worst = max(worst, err.mean())
                # Both decode with FFmpeg and convert with swscale (measured: equal); a level
                # or two of rounding is allowed, not another frame.
                assert err.mean() < 0.5 and err.max() <= 2, (where, cam, err.mean(), err.max())
    print(f"largest mean pixel difference from lerobot's pyav decode: {worst:.3f} levels")


def test_latents_are_the_stored_shards(corpus_dir):
    c = oxemix.Corpus(corpus_dir, cameras=[], latents=True)
    tokens, width = c.latent_shape
    for d in c.datasets:
        lat = corpus_dir / d["name"] / "latents"
        rows = pq.read_table(lat / "index.parquet").to_pylist()
        shards = {}

        def row(shard, r):
            if shard not in shards:
                shards[shard] = load_file(str(lat / f"shard-{shard:05d}.safetensors"))["latents"]
            return shards[shard][r].float().numpy()

        for r in rows[:: max(1, len(rows) // 40)] + rows[-3:]:
            s = c.sample(d["name"], r["episode_index"], r["frame_index"])
            assert s["latent"].shape == (tokens, width)
            assert not s["latent_is_pad"]
            np.testing.assert_array_equal(s["latent"], row(r["shard"], r["row"]))
            if r["future_row"] is None:
                assert s["latent_future_is_pad"] and not s["latent_future"].any()
            else:
                assert not s["latent_future_is_pad"]
                np.testing.assert_array_equal(s["latent_future"],
                                              row(r["future_shard"], r["future_row"]))


def chi2_critical(dof, z=3.0902):
    """The chi-squared quantile at 1 - 0.001 (z, the normal's), by Wilson and Hilferty."""
    return dof * (1 - 2 / (9 * dof) + z * math.sqrt(2 / (9 * dof))) ** 3


def test_sampling_follows_the_probabilities(corpus_dir):
    c = oxemix.Corpus(corpus_dir, cameras=[])
    n = 20000
    counts = Counter(s["dataset"] for s in c.stream(seed=11, count=n))
    names = [d["name"] for d in c.datasets]
    p = np.array([c.probabilities[k] for k in names])
    p = p / p.sum()
    observed = np.array([counts[k] for k in names])
    expected = n * p
    assert (expected > 5).all(), expected
    stat = ((observed - expected) ** 2 / expected).sum()
    # At the 0.001 level: a correct sampler fails one run in a thousand.
    assert stat < chi2_critical(len(names) - 1), (stat, dict(zip(names, observed)), p)
    # Within a dataset, frames uniformly: episodes drawn in proportion to their length.
    big = max(names, key=lambda k: counts[k])
    lengths = {e["episode_index"]: e["length"] for e in c.episodes(big)}
    seen = Counter(s["episode_index"] for s in c.stream(seed=5, count=n) if s["dataset"] == big)
    total = sum(seen.values())
    exp = np.array([total * lengths[k] / sum(lengths.values()) for k in lengths])
    obs = np.array([seen[k] for k in lengths])
    if len(lengths) > 1 and (exp > 5).all():
        stat = ((obs - exp) ** 2 / exp).sum()
        assert stat < chi2_critical(len(lengths) - 1), (stat, obs, exp)


def keys(stream):
    return [(s["dataset"], s["index"]) for s in stream]


def test_a_stream_is_the_same_whatever_its_threads_and_resumes_where_it_stopped(corpus_dir):
    c = oxemix.Corpus(corpus_dir, cameras=["observation.images.primary"], image_size=(32, 32))
    one = keys(c.stream(seed=3, count=60, threads=1))
    assert keys(c.stream(seed=3, count=60, threads=4, prefetch=3)) == one
    assert keys(c.stream(seed=3, start=25, count=35)) == one[25:]
    assert keys(c.stream(seed=3, start=1, step=2, count=30)) == one[1::2]
    assert keys(c.stream(seed=4, count=60)) != one
    seq = keys(c.stream(order="sequential", threads=2))
    assert [i for _, i in seq] == list(range(len(c)))
    s = next(c.stream(seed=3, count=1))
    assert s["observation.images.primary"].shape == (32, 32, 3)
    assert s["observation.images.primary"].dtype == np.uint8


def test_a_batched_stream_is_the_samples_stacked(corpus_dir):
    c = oxemix.Corpus(corpus_dir, cameras=["observation.images.primary"], image_size=(32, 32),
                      latents=True)
    samples = list(c.stream(seed=9, count=10))
    batches = list(c.stream(seed=9, count=10, batch_size=4))
    assert [len(b["task"]) for b in batches] == [4, 4, 2]
    for key in ["action", "mask.action", "action_is_pad", "observation.images.primary",
                "latent", "latent_future", "latent_future_is_pad", "index", "frame_index",
                "episode_index", "timestamp", "dataset_index"]:
        got = np.concatenate([b[key] for b in batches])
        want = np.stack([np.asarray(s[key]) for s in samples])
        np.testing.assert_array_equal(got, want, err_msg=key)
    for key in ["dataset", "task", "annotation.action_text", "annotation.action_int"]:
        assert sum((b[key] for b in batches), []) == [s[key] for s in samples], key
    native = oxemix.Corpus(corpus_dir, cameras=["observation.images.primary"])
    sizes = {native[d["start"]]["observation.images.primary"].shape for d in native.datasets}
    if len(sizes) > 1:
        with pytest.raises(ValueError, match="pass image_size"):
            list(native.stream(order="sequential", batch_size=len(native)))


def test_normalised_actions_are_the_trainers(corpus_dir):
    raw = oxemix.Corpus(corpus_dir, cameras=[])
    norm = oxemix.Corpus(corpus_dir, cameras=[], normalization="dataset")
    grippers = {6, 13}
    for d in raw.datasets:
        stats = norm.normalization[d["name"]]
        for e, f in frames_to_check(raw.episodes(d["name"]))[:6]:
            a = raw.sample(d["name"], e["episode_index"], f)
            b = norm.sample(d["name"], e["episode_index"], f)
            for k in range(CHUNK):
                for slot in range(14):
                    lo, hi = stats["low"][slot], stats["high"][slot]
                    has = slot in grippers or (lo is not None and hi is not None)
                    valid = a["mask.action"][k, slot] == 1 and np.isfinite(a["action"][k, slot]) and has
                    assert b["mask.action"][k, slot] == float(valid)
                    if not valid:
                        assert b["action"][k, slot] == 0
                        continue
                    x = float(a["action"][k, slot])
                    if slot in grippers:
                        want = 1.0 if x >= 0.5 else 0.0
                    else:
                        want = 2 * (x - lo) / (hi - lo + 1e-6) - 1
                        want = min(1.0, max(-1.0, want)) if stats["clip"] else want
                    assert b["action"][k, slot] == pytest.approx(want, abs=1e-5)


def test_the_torch_datasets_split_between_workers_and_collate(corpus_dir):
    opts = dict(cameras=["observation.images.primary"], image_size=(32, 32), latents=True)
    single = [(s["dataset"], int(s["index"])) for s in CorpusStream(corpus_dir, seed=2, count=24, **opts)]
    loader = torch.utils.data.DataLoader(CorpusStream(corpus_dir, seed=2, count=24, **opts),
                                         batch_size=4, num_workers=2)
    seen = []
    for batch in loader:
        assert batch["action"].shape == (4, CHUNK, 14)
        assert batch["observation.images.primary"].dtype == torch.uint8
        assert batch["latent"].dtype == torch.float32
        seen += list(zip(batch["dataset"], batch["index"].tolist()))
    assert sorted(seen) == sorted(single)
    frames = CorpusFrames(corpus_dir, **opts)
    assert len(frames) == len(oxemix.Corpus(corpus_dir, cameras=[]))
    items = list(torch.utils.data.DataLoader(frames, batch_size=None, num_workers=2,
                                             sampler=[0, 5, len(frames) - 1]))
    assert [int(x["index"]) for x in items] == [0, 5, len(frames) - 1]
    direct = oxemix.Corpus(corpus_dir, **opts)[5]
    assert torch.equal(items[1]["action"], torch.from_numpy(direct["action"]))


def test_bad_input_is_named(corpus_dir, tmp_path):
    with pytest.raises(oxemix.CorpusError, match="oxemix.json"):
        oxemix.Corpus(tmp_path)
    with pytest.raises(oxemix.CorpusError, match="no video feature 'observation.images.nope'"):
        oxemix.Corpus(corpus_dir, cameras=["observation.images.nope"])
    with pytest.raises(ValueError, match="unknown order"):
        oxemix.Corpus(corpus_dir, cameras=[]).stream(order="shuffled")
    c = oxemix.Corpus(corpus_dir, cameras=[])
    with pytest.raises(IndexError):
        c[len(c)]
    assert c[-1]["index"] == len(c) - 1
    with pytest.raises(KeyError, match="no dataset 'nope'"):
        c.sample("nope", 0, 0)
