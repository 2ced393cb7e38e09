"""The corpus the tests read: the README's sample (manifests/sample.toml) built, verbalized and
given V-JEPA latents (the tiny encoder of tests/fixtures/latents) by the oxemix binary the Rust
tests built ($OXEMIX_BIN, else $CARGO_TARGET_DIR/debug/oxemix, else target/debug/oxemix)."""

import os
import subprocess
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[3]


def oxemix_bin():
    if os.environ.get("OXEMIX_BIN"):
        return os.environ["OXEMIX_BIN"]
    target = Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    return str(target / "debug" / "oxemix")


def run(*args):
    done = subprocess.run([oxemix_bin(), *map(str, args)], capture_output=True, text=True,
                          env={**os.environ, "SVT_LOG": "1"})
    if done.returncode != 0:
        raise RuntimeError(f"oxemix {' '.join(map(str, args))} failed:\n{done.stderr}")
    return done.stdout


@pytest.fixture(scope="session")
def corpus_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sample") / "corpus"
    run("build", "--manifest", REPO / "manifests/sample.toml", "--out", out, "--progress", "off")
    run("verbalize", "--corpus", out, "--progress", "off")
    run("latents", "--corpus", out, "--progress", "off",
        "--weights", REPO / "tests/fixtures/latents/two_tubelets/model.safetensors", "--offset", "2")
    return out
