"""The Python snippets of docs/PYTHON.md and docs/LATENTS.md run as written, against the test
corpus (at the paths they name: sample-out/corpus, the README's, and corpus/)."""

import os
import re

import pytest

from conftest import REPO

DOCS = ["docs/PYTHON.md", "docs/LATENTS.md"]


def snippets(doc):
    text = (REPO / doc).read_text()
    return re.findall(r"```python\n(.*?)```", text, re.S)


@pytest.mark.parametrize("doc", DOCS)
def test_the_docs_snippets_run(doc, corpus_dir, tmp_path, monkeypatch):
    found = snippets(doc)
    assert found, f"{doc} has no python snippet"
    (tmp_path / "sample-out").mkdir()
    os.symlink(corpus_dir, tmp_path / "sample-out" / "corpus")
    os.symlink(corpus_dir, tmp_path / "corpus")
    monkeypatch.chdir(tmp_path)
    for i, code in enumerate(found):
        try:
            exec(compile(code, f"{doc} snippet {i + 1}", "exec"), {"__name__": "__main__"})
        except Exception as e:
            raise AssertionError(f"{doc} snippet {i + 1} failed: {e!r}\n{code}") from e
