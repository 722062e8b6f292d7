"""Pre-encoded latent clips on disk: ``.npz`` shards of (latent, text) pairs.

Layout of a dataset directory::

  <dir>/shard-00000.npz   latent [N, T, H, W, C] (float16/float32), text [N, X, E] (float16/32)
  <dir>/shard-00001.npz   ...

Every shard must agree on (T, H, W, C) and E; text shorter than the configured X is zero-padded
(prompts past their length are zeros in T5 output), longer text is an error. Shards are written
atomically (``write_shard``). ``LatentShardDataset.batch(step)`` samples clips with replacement by
a pure function of (seed, step), so a resumed run sees the batches of an uninterrupted one.
"""

from __future__ import annotations

import functools
import glob
import os
import tempfile

import numpy as np


def write_shard(path: str | os.PathLike, latent: np.ndarray, text: np.ndarray) -> None:
  """Writes one shard atomically (temporary file in the same directory, then rename).

  Args:
    path: destination ``.npz``.
    latent: [N, T, H, W, C] latents.
    text: [N, X, E] text embeddings.

  Raises:
    ValueError: wrong ranks or differing N.
  """
  if latent.ndim != 5 or text.ndim != 3 or latent.shape[0] != text.shape[0]:
    raise ValueError(
      f"write_shard({path}): need latent [N, T, H, W, C] and text [N, X, E] with equal N, "
      f"got {latent.shape} and {text.shape}"
    )
  path = os.fspath(path)
  fd, tmp = tempfile.mkstemp(suffix=".npz.tmp", dir=os.path.dirname(os.path.abspath(path)))
  try:
    with os.fdopen(fd, "wb") as f:
      np.savez(f, latent=latent, text=text)
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise


class LatentShardDataset:
  """Random batches from a directory of latent shards."""

  def __init__(self, directory: str | os.PathLike, batch_size: int, text_tokens: int, seed: int = 0):
    """Indexes ``directory`` (reads every shard's header once).

    Args:
      directory: folder of ``*.npz`` shards.
      batch_size: global batch size B.
      text_tokens: X, text length after zero-padding.
      seed: sampling seed.

    Raises:
      FileNotFoundError: no shards.
      ValueError: a shard lacks a key or disagrees in shape (names the file).
    """
    self.directory = os.fspath(directory)
    self.files = sorted(glob.glob(os.path.join(self.directory, "*.npz")))
    if not self.files:
      raise FileNotFoundError(f"no *.npz latent shards in {self.directory}")
    self.batch_size, self.text_tokens, self.seed = batch_size, text_tokens, seed
    sizes, clip_shape, text_dim = [], None, None
    for f in self.files:
      with np.load(f) as z:
        for key in ("latent", "text"):
          if key not in z:
            raise ValueError(f"{f}: missing array {key!r} (has {sorted(z.files)})")
        lat, txt = z["latent"], z["text"]
      if lat.ndim != 5 or txt.ndim != 3 or lat.shape[0] != txt.shape[0]:
        raise ValueError(f"{f}: latent {lat.shape} / text {txt.shape}; expected [N,T,H,W,C] / [N,X,E]")
      if clip_shape is None:
        clip_shape, text_dim = lat.shape[1:], txt.shape[2]
      if lat.shape[1:] != clip_shape:
        raise ValueError(f"{f}: latent clip shape {lat.shape[1:]} != {clip_shape} of {self.files[0]}")
      if txt.shape[2] != text_dim:
        raise ValueError(f"{f}: text width {txt.shape[2]} != {text_dim} of {self.files[0]}")
      if txt.shape[1] > text_tokens:
        raise ValueError(f"{f}: {txt.shape[1]} text tokens > configured text_tokens {text_tokens}")
      sizes.append(lat.shape[0])
    self.clip_shape, self.text_dim = tuple(clip_shape), int(text_dim)
    self._offsets = np.cumsum([0] + sizes)

  def __len__(self) -> int:
    return int(self._offsets[-1])

  @functools.lru_cache(maxsize=8)
  def _shard(self, i: int) -> tuple[np.ndarray, np.ndarray]:
    with np.load(self.files[i]) as z:
      return z["latent"], z["text"]

  def clip(self, index: int) -> tuple[np.ndarray, np.ndarray]:
    """One (latent [T, H, W, C], text [X, E]) pair, float32, text zero-padded to X."""
    shard = int(np.searchsorted(self._offsets, index, side="right") - 1)
    lat, txt = self._shard(shard)
    row = index - self._offsets[shard]
    text = np.zeros((self.text_tokens, self.text_dim), np.float32)
    text[: txt.shape[1]] = txt[row]
    return lat[row].astype(np.float32), text

  def batch(self, step: int) -> dict[str, np.ndarray]:
    """The global batch of ``step``."""
    rng = np.random.default_rng([self.seed, int(step)])
    idx = rng.integers(0, len(self), size=self.batch_size)
    clips = [self.clip(int(i)) for i in idx]
    return {"latent": np.stack([c[0] for c in clips]), "text": np.stack([c[1] for c in clips])}
