"""What lerobot makes of a (broken) dataset: whether it fails, and what it returns wrong.

Usage: lerobot_misreads.py DATASET_DIR
       lerobot_misreads.py --serve     (one {"root": DATASET_DIR, "hf_home": DIR} a line on stdin,
                                        one JSON line back each: the tests pay for importing
                                        torch and lerobot once)

Does what a training run does with it: loads it with lerobot's LeRobotDataset (offline) and a
16-step `delta_timestamps` window of actions, makes the policy features from its metadata
(`dataset_to_policy_features`, as make_policy does), aggregates its statistics with another
dataset's (`aggregate_stats`, as training on several datasets does), reads every item, normalises each item's
action with lerobot's own NormalizerProcessorStep in QUANTILES mode (what pi0/pi0.5 configure),
opens each episode alone (`episodes=[k]`, as a fine-tune on a subset does) and through episode
filters on its metadata (`episode_filter=` on `episode_index` and on `length`, as lerobot's docs
show), reads the episodes' tasks as lerobot-train's `--dataset.eval_split` does, and asks for the
data file of each episode as a download of some episodes from the Hub does
(`get_data_file_path`). Prints one JSON object:
  fails            the first exception ("where: Type: message"), or null
  items            items read before it
  task_not_text    items whose `task` is not a string (the task's row number, say)
  none_keys        keys some item returned None for
  wrong_index      items whose `index` is not their position
  wrong_time       items whose `timestamp` is not frame_index / fps (to 1e-4 s)
  wrong_padding    items whose `action_is_pad` does not mark exactly the steps past the end of
                   their episode (as the data's own episode_index column has it)
  wrong_selection  episodes that `episodes=[k]` or a filter returns other frames for
  action_features  the keys make_policy would treat as the policy's outputs (type ACTION)
"""
import json
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature  # noqa: E402
from lerobot.datasets.compute_stats import aggregate_stats  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata  # noqa: E402
from lerobot.processor.normalize_processor import NormalizerProcessorStep  # noqa: E402
from lerobot.utils.feature_utils import dataset_to_policy_features  # noqa: E402


def misreads(root):
    seen = {"fails": None, "items": 0, "task_not_text": 0, "none_keys": [], "wrong_index": 0, "wrong_time": 0,
            "wrong_padding": 0, "wrong_selection": 0, "action_features": []}
    where = "load"
    try:
        fps = LeRobotDatasetMetadata("oxemix/broken", root=root).fps
        window = [k / fps for k in range(16)]
        ds = LeRobotDataset("oxemix/broken", root=root, delta_timestamps={"action": window})
        where = "policy features"
        policy = dataset_to_policy_features(ds.meta.features)
        seen["action_features"] = sorted(k for k, f in policy.items() if f.type == FeatureType.ACTION)
        where = "stats aggregation"
        aggregate_stats([ds.meta.stats, ds.meta.stats])
        where = "normaliser"
        width = ds.meta.features["action"]["shape"][0]
        normaliser = NormalizerProcessorStep.from_lerobot_dataset(
            ds,
            {"action": PolicyFeature(type=FeatureType.ACTION, shape=(width,))},
            {FeatureType.ACTION: NormalizationMode.QUANTILES},
        )
        none_keys = set()
        episode_of = [int(e) for e in ds.hf_dataset["episode_index"]]
        for i in range(len(ds)):
            where = f"item {i}"
            item = ds[i]
            normaliser._normalize_action(torch.as_tensor(item["action"]), inverse=False)
            seen["items"] += 1
            if not isinstance(item["task"], str):
                seen["task_not_text"] += 1
            none_keys.update(k for k, v in item.items() if v is None)
            if int(item["index"]) != i:
                seen["wrong_index"] += 1
            if abs(float(item["timestamp"]) - int(item["frame_index"]) / fps) > 1e-4:
                seen["wrong_time"] += 1
            left = sum(1 for e in episode_of[i:] if e == episode_of[i]) - 1
            if [bool(p) for p in item["action_is_pad"]] != [k > left for k in range(16)]:
                seen["wrong_padding"] += 1
        seen["none_keys"] = sorted(none_keys)
        for k in sorted(set(episode_of)):
            where = f"episodes=[{k}]"
            alone = LeRobotDataset("oxemix/broken", root=root, episodes=[k])
            got = [int(alone[j]["episode_index"]) for j in range(len(alone))]
            if got != [k] * episode_of.count(k):
                seen["wrong_selection"] += 1
            n = episode_of.count(k)
            where = f"episode_filter on episode_index == {k}"
            alone = LeRobotDataset("oxemix/broken", root=root, episode_filter=lambda ep, k=k: ep["episode_index"] == k)
            if [int(alone[j]["episode_index"]) for j in range(len(alone))] != [k] * n:
                seen["wrong_selection"] += 1
            where = f"episode_filter on length == {n}"
            alone = LeRobotDataset("oxemix/broken", root=root, episode_filter=lambda ep, n=n: ep["length"] == n)
            if k not in {int(alone[j]["episode_index"]) for j in range(len(alone))}:
                seen["wrong_selection"] += 1
            where = f"get_data_file_path({k})"
            ds.meta.get_data_file_path(k)
        where = "eval split (the episodes' tasks)"
        [tasks[0] for tasks in ds.meta.episodes["tasks"]]
    except Exception as e:  # noqa: BLE001 - what lerobot raised is the finding
        seen["fails"] = f"{where}: {type(e).__name__}: {str(e)[:300]}"
    return seen


if __name__ == "__main__":
    if sys.argv[1] == "--serve":
        from serve_requests import serve

        serve(lambda request: misreads(request["root"]))
    else:
        print(json.dumps(misreads(sys.argv[1])))
