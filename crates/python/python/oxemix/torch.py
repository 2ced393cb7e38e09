"""PyTorch datasets over an oxemix corpus.

``CorpusStream`` is an ``IterableDataset``: samples in the corpus's seeded order (drawn by its
sampling probabilities, or every frame in turn), split between a ``DataLoader``'s workers by
position (worker w of n takes positions w, w + n, ...), so the same seed gives the same samples
whatever the number of workers. ``CorpusFrames`` is a map-style ``Dataset`` over the corpus's
frames by global index. Both open the corpus in each worker (a ``Corpus`` is not pickled) and
give tensors that share the loader's buffers (``torch.from_numpy``).
"""

import math
import os

import numpy as np
import torch
from torch.utils.data import Dataset, IterableDataset, get_worker_info

from . import Corpus


def to_torch(sample):
    """A sample's arrays as tensors (sharing their memory); other values as they are."""
    return {
        k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v
        for k, v in sample.items()
    }


class CorpusStream(IterableDataset):
    """The samples of ``Corpus(path, **options).stream(order=order, seed=seed)`` from position
    ``start``, ``count`` of them at most (``None``: without end for ``"sampled"``, every frame
    for ``"sequential"``), split between the DataLoader's workers. ``threads``: the loader's
    threads in each worker (default: 1 in a worker, every core without workers)."""

    def __init__(self, path, *, order="sampled", seed=0, start=0, count=None, threads=None,
                 prefetch=64, batch_size=None, **options):
        super().__init__()
        self.path, self.order, self.seed = str(path), order, seed
        self.start, self.count, self.threads, self.prefetch = start, count, threads, prefetch
        self.batch_size = batch_size
        self.options = options

    def __iter__(self):
        info = get_worker_info()
        w, n = (info.id, info.num_workers) if info is not None else (0, 1)
        threads = self.threads if self.threads is not None else (1 if info is not None else None)
        count = None
        if self.count is not None:
            count = max(0, math.ceil((self.count - w) / n))
        corpus = Corpus(self.path, **self.options)
        stream = corpus.stream(order=self.order, seed=self.seed, start=self.start + w, step=n,
                               count=count, threads=threads, prefetch=self.prefetch,
                               batch_size=self.batch_size)
        for sample in stream:
            yield to_torch(sample)


class CorpusFrames(Dataset):
    """The corpus's frames by global index (``Corpus(path, **options)[i]``)."""

    def __init__(self, path, **options):
        super().__init__()
        self.path, self.options = str(path), options
        self._corpus = Corpus(self.path, **self.options)
        self._pid = os.getpid()
        self._len = len(self._corpus)

    def _open(self):
        # A worker (forked or spawned) opens the corpus itself: no decoder crosses a fork.
        if self._corpus is None or self._pid != os.getpid():
            self._corpus = Corpus(self.path, **self.options)
            self._pid = os.getpid()
        return self._corpus

    def __len__(self):
        return self._len

    def __getitem__(self, i):
        return to_torch(self._open()[i])

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_corpus"] = None
        return state
