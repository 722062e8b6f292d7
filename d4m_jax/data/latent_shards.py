"""Pre-encoded latent clips on disk: ``.npz`` shards of (latent, text) pairs.

Layout of a dataset directory::

  <dir>/shard-00000.npz   latent [N, T, H, W, C] (float16/float32), text [N, X, E] (float16/32)
  <dir>/shard-00001.npz   ...

Every shard must agree on (T, H, W, C) and E; text shorter than the configured X is zero-padded
(prompts past their length are zeros in T5 output), longer text is an error. Shards are written
atomically (``write_shard``). ``LatentShardDataset.batch(step)`` samples clips with replacement by
a pure function of (seed, step), so a resumed run sees the batches of an uninterrupted one;
``example(index)`` is the random access ``d4m_jax.data.loader.EpochLoader`` shuffles by epoch.

A shard may carry further per-clip arrays with leading N (``experiments.pretokenize`` stores
``task``, ``language``, ``source_file``, ``source_demo``, ``source_steps`` [N, n],
``num_steps``); they are returned by ``metadata(index)`` and ignored by training.
"""

from __future__ import annotations

import functools
import glob
import os
import struct
import zipfile

import numpy as np

from d4m_jax.data import atomic


def write_shard(path: str | os.PathLike, latent: np.ndarray, text: np.ndarray,
                **metadata: np.ndarray) -> None:
  """Writes one shard atomically (temporary file in the same directory, then rename).

  Args:
    path: destination ``.npz``.
    latent: [N, T, H, W, C] latents.
    text: [N, X, E] text embeddings.
    **metadata: further per-clip arrays [N, ...] (strings as NumPy unicode arrays).

  Raises:
    ValueError: wrong ranks or differing N.
  """
  if latent.ndim != 5 or text.ndim != 3 or latent.shape[0] != text.shape[0]:
    raise ValueError(
      f"write_shard({path}): need latent [N, T, H, W, C] and text [N, X, E] with equal N, "
      f"got {latent.shape} and {text.shape}"
    )
  for key, value in metadata.items():
    if key in ("latent", "text") or np.shape(value)[:1] != (latent.shape[0],):
      raise ValueError(f"write_shard({path}): metadata {key!r} has shape {np.shape(value)}, "
                       f"expected leading N = {latent.shape[0]} (and not 'latent' / 'text')")
  with atomic.atomic_path(path, suffix=".npz.tmp") as tmp:
    with open(tmp, "wb") as f:
      np.savez(f, latent=latent, text=text, **metadata)


def open_arrays(path: str) -> dict[str, np.ndarray]:
  """The arrays of an ``.npz``, memory-mapped where stored uncompressed (``np.savez``).

  Reading one clip of a memory-mapped shard touches only that clip's bytes, so random access
  over many large shards (what an epoch-shuffled loader does) neither reads nor caches whole
  shards. Members that are compressed (``np.savez_compressed``), empty or of object dtype are
  loaded with ``np.load`` instead.

  Raises:
    ValueError: not a readable ``.npz`` (names the file).
  """
  out = {}
  try:
    with zipfile.ZipFile(path) as z, open(path, "rb") as f:
      for info in z.infolist():
        name = info.filename[: -len(".npy")] if info.filename.endswith(".npy") else info.filename
        out[name] = None
        if info.compress_type != zipfile.ZIP_STORED:
          continue
        # The member's data follow its 30-byte local header, file name and extra field.
        f.seek(info.header_offset + 26)
        name_len, extra_len = struct.unpack("<HH", f.read(4))
        f.seek(info.header_offset + 30 + name_len + extra_len)
        version = np.lib.format.read_magic(f)
        read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                       else np.lib.format.read_array_header_2_0)
        shape, fortran, dtype = read_header(f)
        if dtype.hasobject or not np.prod(shape):
          continue
        out[name] = np.memmap(path, dtype=dtype, mode="r", offset=f.tell(), shape=shape,
                              order="F" if fortran else "C")
    missing = [k for k, v in out.items() if v is None]
    if missing:
      with np.load(path, allow_pickle=False) as z:
        out.update({k: z[k] for k in missing})
  except (OSError, zipfile.BadZipFile, ValueError) as e:
    raise ValueError(f"{path}: not a readable .npz shard ({e})") from e
  return out


class LatentShardDataset:
  """Random batches from a directory of latent shards."""

  def __init__(self, directory: str | os.PathLike, batch_size: int, text_tokens: int,
               seed: int = 0):
    """Indexes ``directory`` (reads every shard's array headers once).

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
      z = open_arrays(f)  # headers only for memory-mapped members
      for key in ("latent", "text"):
        if key not in z:
          raise ValueError(f"{f}: missing array {key!r} (has {sorted(z)})")
      lat, txt = z["latent"], z["text"]
      if lat.ndim != 5 or txt.ndim != 3 or lat.shape[0] != txt.shape[0]:
        raise ValueError(
          f"{f}: latent {lat.shape} / text {txt.shape}; expected [N,T,H,W,C] / [N,X,E]")
      if clip_shape is None:
        clip_shape, text_dim = lat.shape[1:], txt.shape[2]
      if lat.shape[1:] != clip_shape:
        raise ValueError(
          f"{f}: latent clip shape {lat.shape[1:]} != {clip_shape} of {self.files[0]}")
      if txt.shape[2] != text_dim:
        raise ValueError(f"{f}: text width {txt.shape[2]} != {text_dim} of {self.files[0]}")
      if txt.shape[1] > text_tokens:
        raise ValueError(f"{f}: {txt.shape[1]} text tokens > configured text_tokens {text_tokens}")
      sizes.append(lat.shape[0])
    self.clip_shape, self.text_dim = tuple(clip_shape), int(text_dim)
    self._offsets = np.cumsum([0] + sizes)

  def __len__(self) -> int:
    return int(self._offsets[-1])

  @functools.lru_cache(maxsize=64)
  def _shard(self, i: int) -> tuple[np.ndarray, np.ndarray]:
    z = open_arrays(self.files[i])  # memory maps: cheap to keep, rows read on access
    return z["latent"], z["text"]

  def clip(self, index: int) -> tuple[np.ndarray, np.ndarray]:
    """One (latent [T, H, W, C], text [X, E]) pair, float32, text zero-padded to X."""
    shard = int(np.searchsorted(self._offsets, index, side="right") - 1)
    lat, txt = self._shard(shard)
    row = index - self._offsets[shard]
    text = np.zeros((self.text_tokens, self.text_dim), np.float32)
    text[: txt.shape[1]] = txt[row]
    return lat[row].astype(np.float32), text

  def example(self, index: int) -> dict[str, np.ndarray]:
    """``{"latent": [T, H, W, C], "text": [X, E]}`` float32 (the ``EpochLoader`` source)."""
    latent, text = self.clip(index)
    return {"latent": latent, "text": text}

  def metadata(self, index: int) -> dict[str, np.ndarray]:
    """The per-clip arrays other than latent / text stored with clip ``index``."""
    shard = int(np.searchsorted(self._offsets, index, side="right") - 1)
    row = index - self._offsets[shard]
    z = open_arrays(self.files[shard])
    return {k: np.array(v[row]) for k, v in z.items() if k not in ("latent", "text")}

  def batch(self, step: int) -> dict[str, np.ndarray]:
    """The global batch of ``step``."""
    rng = np.random.default_rng([self.seed, int(step)])
    idx = rng.integers(0, len(self), size=self.batch_size)
    clips = [self.clip(int(i)) for i in idx]
    return {"latent": np.stack([c[0] for c in clips]), "text": np.stack([c[1] for c in clips])}
