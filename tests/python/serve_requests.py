"""The `--serve` loop of the lerobot check scripts (lerobot_frames.py, lerobot_misreads.py).

Each line on stdin is one JSON request naming its own Hugging Face cache (`hf_home`, under the
test's directory); each is answered with one JSON line. A test binary so pays for importing
torch and lerobot once per interpreter instead of once per check.
"""
import json
import os
import sys


def use_cache(hf_home):
    """Hugging Face datasets' cache for the next request."""
    import datasets

    os.environ["HF_HOME"] = hf_home
    datasets.config.HF_DATASETS_CACHE = os.path.join(hf_home, "datasets")


def serve(handle):
    """Answers every request on stdin with `handle(request)`, until stdin closes."""
    for line in sys.stdin:
        request = json.loads(line)
        use_cache(request["hf_home"])
        print(json.dumps(handle(request)), flush=True)
