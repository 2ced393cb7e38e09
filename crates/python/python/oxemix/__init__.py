"""Read an oxemix corpus as training samples.

``Corpus(path)`` opens a corpus built by ``oxemix build`` (a directory with ``oxemix.json``):
its datasets, episodes, sampling probabilities and statistics, and its samples, by index
(``corpus[i]``, the corpus's frames dataset by dataset) or as a stream made ahead on the
loader's threads (``corpus.stream(...)``). A sample is a dict keyed as LeRobot keys its items:
each camera's frame as (height, width, 3) uint8, ``action`` and ``mask.action`` as (16, 14)
float32 (the 16-step chunk from the frame; past the episode's end the last step repeated and
``action_is_pad`` set, as LeRobot's ``delta_timestamps`` pads), ``task``, the descriptions
``annotation.action_text`` and ``annotation.action_int``, and with ``latents=True`` the V-JEPA
``latent`` and ``latent_future`` as (tokens, width) float32 (zeros where the corpus has none, the
future's past the episode's end, with ``latent_is_pad`` / ``latent_future_is_pad`` set).

``oxemix.torch`` has the PyTorch datasets over it. See docs/PYTHON.md.
"""

from ._native import ACTION_DIM, CHUNK, Corpus, CorpusError, Stream

__all__ = ["ACTION_DIM", "CHUNK", "Corpus", "CorpusError", "Stream"]
