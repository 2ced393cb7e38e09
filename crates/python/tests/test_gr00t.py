"""Each corpus dataset read the way VLAFlow's own loader reads it (LeRobotSingleDataset in
vlaflow/dataloader/gr00t_lerobot/datasets.py, GR00T's schema): its meta/modality.json maps onto
exactly our columns, the files it opens for an episode are that episode's, the tasks it looks up
are lerobot's, and meta/stats_gr00t.json holds the statistics it would otherwise compute.

Neither VLAFlow nor Isaac-GR00T is on the package registries (both install from a clone, with
torch, decord and their own pins), so their reading is written out here, step by step, from their
source: the steps are named after the functions they stand for."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.video_utils import decode_video_frames

from conftest import REPO, run

ACTION_NAMES = ["left_x", "left_y", "left_z", "left_roll", "left_pitch", "left_yaw",
                "left_gripper", "right_x", "right_y", "right_z", "right_roll", "right_pitch",
                "right_yaw", "right_gripper"]
TASK = "annotation.human.action.task_description"


def datasets(corpus):
    m = json.loads((corpus / "oxemix.json").read_text())
    return [(d, corpus / d["path"]) for d in m["datasets"] if d["path"] is not None]


def get_key_meta(modality, key):
    """GR00T's key resolution: the modality before the first dot, the rest its subkey."""
    section, subkey = key.split(".", 1)
    return modality[section][subkey]


def trajectories(root):
    """_get_trajectories (v3.0): every row of meta/episodes/*/*.parquet."""
    files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    return pd.concat([pd.read_parquet(f) for f in files]).reset_index(drop=True)


def trajectory_data(root, info, episode):
    """get_trajectory_data_lerobot_v3: the data file named by the episode's data indices, then
    its rows whose episode_index is the episode's."""
    path = root / info["data_path"].format(chunk_index=int(episode["data/chunk_index"]),
                                           file_index=int(episode["data/file_index"]))
    df = pd.read_parquet(path)
    return df.loc[df["episode_index"] == int(episode["episode_index"])].copy()


def video_path(root, info, episode, original_key):
    """get_video_path: the camera's file formatted with the episode's *data* file indices (the
    loader reads the videos/<key>/ index columns and does not use them)."""
    return root / info["video_path"].format(video_key=original_key,
                                            chunk_index=int(episode["data/chunk_index"]),
                                            file_index=int(episode["data/file_index"]))


def tasks_table(root):
    """_get_tasks (v3.0): the task strings are tasks.parquet's pandas index; looked up by row."""
    df = pd.read_parquet(root / "meta" / "tasks.parquet").reset_index()
    df = df.rename(columns={"index": "task"})
    return df[["task_index", "task"]]


def state_or_action(data, modality, key):
    """get_state_or_action: original_key's values, sliced [start:end], as float64."""
    meta = get_key_meta(modality, key)
    values = np.vstack(data[meta["original_key"]].to_numpy())
    return values[:, meta["start"]:meta["end"]].astype(np.float64)


def check_reading(root, lerobot_frames=2):
    info = json.loads((root / "meta" / "info.json").read_text())
    modality = json.loads((root / "meta" / "modality.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert set(modality) == {"state", "action", "video", "annotation"}
    assert list(modality["action"]) == ACTION_NAMES
    lerobot = LeRobotDataset(f"oxemix/{root.name}", root=root, video_backend="pyav")
    tasks = tasks_table(root)
    cameras = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    assert sorted(modality["video"]) == sorted(k.removeprefix("observation.images.")
                                               for k in cameras)
    for _, episode in trajectories(root).iterrows():
        data = trajectory_data(root, info, episode)
        assert len(data) == episode["length"]
        # The 14 action keys, concatenated in a data config's order, are the action column;
        # the state keys are observation.state.
        actions = np.hstack([state_or_action(data, modality, f"action.{k}")
                             for k in modality["action"]])
        np.testing.assert_array_equal(actions, np.vstack(data["action"].to_numpy()))
        if modality["state"]:
            state = np.hstack([state_or_action(data, modality, f"state.{k}")
                               for k in modality["state"]])
            np.testing.assert_array_equal(state, np.vstack(data["observation.state"].to_numpy()))
        # The video file the loader opens is the episode's own.
        for subkey, v in modality["video"].items():
            key = v["original_key"]
            own = root / info["video_path"].format(
                video_key=key, chunk_index=int(episode[f"videos/{key}/chunk_index"]),
                file_index=int(episode[f"videos/{key}/file_index"]))
            assert video_path(root, info, episode, key) == own and own.is_file(), (subkey, own)
        # get_language: task_index through tasks.parquet, strings as they are.
        meta = get_key_meta(modality, TASK)
        assert meta["original_key"] == "task_index"
        looked_up = tasks.loc[data["task_index"].to_numpy()]["task"].tolist()
        first = int(data["index"].iloc[0])
        assert looked_up[0] == lerobot[first]["task"]
        for subkey, a in modality["annotation"].items():
            assert a["original_key"] in data.columns, subkey
        # Frames at timestamp + from_timestamp in that file, as get_video seeks them, are the
        # frames lerobot gives for the same rows.
        for row in range(min(lerobot_frames, len(data))):
            item = lerobot[int(data["index"].iloc[row])]
            for key in cameras:
                ts = float(data["timestamp"].iloc[row]) + float(episode[f"videos/{key}/from_timestamp"])
                frame = decode_video_frames(video_path(root, info, episode, key), [ts], 1e-4,
                                            backend="pyav")
                np.testing.assert_array_equal(frame[0].numpy(), item[key].numpy())

def test_vlaflow_reads_exactly_our_columns_files_and_tasks(corpus_dir):
    checked = 0
    for d, root in datasets(corpus_dir):
        check_reading(root)
        checked += 1
    assert checked >= 4


def test_an_episodes_videos_share_its_data_file_index_when_files_roll_over(tmp_path):
    """VLAFlow's loader opens an episode's video by its data file's indices: a corpus whose
    files roll over (here after every episode's video) keeps them equal."""
    out = tmp_path / "corpus"
    run("build", "--manifest", REPO / "manifests/sample.toml", "--out", out, "--progress", "off",
        "--video-file-size-mb", "0.001")
    rolled = 0
    for d, root in datasets(out):
        check_reading(root, lerobot_frames=1)
        eps = trajectories(root)
        rolled += int(eps["data/file_index"].nunique() > 1)
        for key in [c for c in eps.columns if c.startswith("videos/") and c.endswith("/file_index")]:
            assert eps[key].tolist() == eps["data/file_index"].tolist(), (root.name, key)
    assert rolled >= 2


def vlaflow_statistics(root):
    """calculate_dataset_statistics: every column of data/*/*.parquet stacked as float32 (a
    column that does not stack, a string one, is left out), its mean, population std, min, max
    and numpy's linear q01 and q99."""
    frames = pd.concat([pd.read_parquet(p) for p in sorted(root.glob("data/*/*.parquet"))])
    out = {}
    for column in frames.columns:
        if "task_info" in column:
            continue
        try:
            x = np.vstack([np.asarray(v, dtype=np.float32) for v in frames[column]])
        except (ValueError, TypeError):
            continue
        out[column] = {"mean": x.mean(0), "std": x.std(0), "min": x.min(0), "max": x.max(0),
                       "q01": np.quantile(x, 0.01, axis=0), "q99": np.quantile(x, 0.99, axis=0)}
    return out


def test_stats_gr00t_is_what_vlaflow_would_compute_and_stamped_so_it_is_used(corpus_dir):
    for d, root in datasets(corpus_dir):
        cached = json.loads((root / "meta" / "stats_gr00t.json").read_text())
        # _load_stats_cache: used as it is only with this stamp (mode "abs": actions as stored).
        assert cached["__format_version"] == 2
        assert cached["__cache_config"] == {"schema_version": 2, "mode": "abs"}
        want = vlaflow_statistics(root)
        got = cached["statistics"]
        assert sorted(got) == sorted(want), root.name
        for column, w in want.items():
            span = np.maximum(w["max"] - w["min"], 0)
            for stat in ("mean", "std", "min", "max"):
                np.testing.assert_allclose(got[column][stat], w[stat], rtol=1e-5, atol=1e-6,
                                           err_msg=f"{root.name} {column} {stat}")
            for stat in ("q01", "q99"):
                # lerobot::stats: within 6.2e-5 of the range of numpy's linear quantile.
                assert np.all(np.abs(np.asarray(got[column][stat]) - w[stat])
                              <= 6.2e-5 * span + 1e-6), (root.name, column, stat)
        # _get_metadata: each action key's statistics are the action column's, sliced.
        modality = json.loads((root / "meta" / "modality.json").read_text())
        for subkey, meta in modality["action"].items():
            stat = np.asarray(got[meta["original_key"]]["q99"])[meta["start"]:meta["end"]]
            assert stat.shape == (1,), subkey


def test_slot_semantics_say_what_modality_json_pads(corpus_dir):
    """absolute in modality.json (repeat the last row past an episode's end, else 0) follows the
    per-slot semantics oxemix.json records: steps are padded with 0, targets repeated."""
    m = json.loads((corpus_dir / "oxemix.json").read_text())
    for d, root in datasets(corpus_dir):
        slots = d["action"]
        assert [s["name"] for s in slots] == ACTION_NAMES
        prov = json.loads((root / "meta" / "oxemix.json").read_text())
        assert prov["action"]["slots"] == slots
        modality = json.loads((root / "meta" / "modality.json").read_text())
        for s in slots:
            steps = s.get("kind") in ("delta", "velocity")
            assert modality["action"][s["name"]]["absolute"] is (not steps), (root.name, s)
            if s["quantity"] == "gripper":
                assert s["convention"] == "1 = open, 0 = closed"
    assert m["format"]
