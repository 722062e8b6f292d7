"""Precomputed text embeddings (e.g. T5-11B made elsewhere), looked up by prompt.

Accepted files, keyed by the prompt string itself (exact match after stripping surrounding
whitespace):

- ``.safetensors``: one tensor per prompt;
- ``.npz``: one array per prompt (``np.savez(f, **{prompt: emb})``);
- a directory: every ``*.safetensors`` / ``*.npz`` in it (a prompt stored twice is an error).

Each value is a Cosmos-layout embedding ``[L_p, E]`` (or ``[1, L_p, E]``, a batch of one) in
float16/32: either the full ``[512, 1024]`` with zeros past the prompt, or trimmed to the prompt's
``L_p`` tokens as Cosmos stores training data (``scripts/get_t5_embeddings.py``). Reading
zero-pads to ``length``; nonzero rows past ``length`` are an error rather than a silent cut.
``write_precomputed`` writes such a file (trimmed float16, atomically).
"""

from __future__ import annotations

import difflib
import glob
import os
import zipfile
from typing import Mapping, Sequence

import numpy as np

from d4m_jax.data import atomic
from d4m_jax.text import encoder

SUFFIXES = (".safetensors", ".npz")


def _keys(path: str) -> list[str]:
  if path.endswith(".safetensors"):
    from safetensors import safe_open  # pylint: disable=import-outside-toplevel

    with safe_open(path, framework="numpy") as f:
      return list(f.keys())
  with zipfile.ZipFile(path) as z:  # np.load's key is the member name without ".npy"
    return [n[: -len(".npy")] if n.endswith(".npy") else n for n in z.namelist()]


def _load(path: str, key: str) -> np.ndarray:
  if path.endswith(".safetensors"):
    from safetensors import safe_open  # pylint: disable=import-outside-toplevel

    with safe_open(path, framework="numpy") as f:
      return f.get_tensor(key)
  with np.load(path, allow_pickle=False) as z:
    return z[key]


class PrecomputedTextEncoder:
  """Looks prompts up in precomputed-embedding files; returns [N, length, dim] float32."""

  def __init__(self, path: str | os.PathLike, length: int = encoder.COSMOS_TEXT_LENGTH,
               dim: int = encoder.COSMOS_TEXT_DIM):
    """Indexes the prompts stored at ``path`` (arrays are read on use).

    Raises:
      FileNotFoundError: no such file, or a directory without embedding files.
      ValueError: an unsupported suffix, an unreadable file, or a prompt in two files.
    """
    self.path, self.length, self.dim = os.fspath(path), int(length), int(dim)
    if os.path.isdir(self.path):
      files = sorted(f for s in SUFFIXES for f in glob.glob(os.path.join(self.path, "*" + s)))
      if not files:
        raise FileNotFoundError(f"{self.path}: no {' / '.join(SUFFIXES)} embedding files")
    elif os.path.isfile(self.path):
      if not self.path.endswith(SUFFIXES):
        raise ValueError(f"{self.path}: unsupported embedding file; expected {SUFFIXES}")
      files = [self.path]
    else:
      raise FileNotFoundError(f"{self.path}: no such embedding file or directory")
    self._index: dict[str, tuple[str, str]] = {}  # stripped prompt -> (file, key)
    for f in files:
      try:
        keys = _keys(f)
      except Exception as e:  # safetensors / zipfile raise assorted errors on corrupt files
        raise ValueError(f"{f}: not a readable {os.path.splitext(f)[1]} file ({e})") from e
      for k in keys:
        p = k.strip()
        if p in self._index:
          raise ValueError(f"{f}: prompt {k!r} is also stored in {self._index[p][0]}")
        self._index[p] = (f, k)
    self._cache: dict[str, np.ndarray] = {}

  @property
  def prompts(self) -> list[str]:
    return sorted(self._index)

  def embed(self, prompt: str) -> np.ndarray:
    """One prompt's [length, dim] float32 embedding, zero-padded.

    Raises:
      KeyError: the prompt is not stored (names the path and the closest stored prompts).
      ValueError: the stored array has the wrong shape or nonzero rows past ``length``.
    """
    p = prompt.strip()
    if p in self._cache:
      return self._cache[p]
    if p not in self._index:
      close = difflib.get_close_matches(p, list(self._index), n=3)
      raise KeyError(f"{self.path}: no precomputed embedding for prompt {prompt!r} "
                     f"({len(self._index)} stored; closest: {close})")
    file, key = self._index[p]
    emb = _load(file, key)
    if emb.ndim == 3 and emb.shape[0] == 1:
      emb = emb[0]
    if emb.ndim != 2 or emb.shape[1] != self.dim:
      raise ValueError(f"{file}: embedding {key!r} has shape {emb.shape}, expected [L <= "
                       f"{self.length}, {self.dim}]")
    n = encoder.prompt_length(emb)
    if n > self.length:
      raise ValueError(f"{file}: embedding {key!r} has {n} nonzero tokens (shape {emb.shape}), "
                       f"more than length {self.length}")
    out = np.zeros((self.length, self.dim), np.float32)
    out[:n] = emb[:n]
    self._cache[p] = out
    return out

  def encode(self, prompts: Sequence[str]) -> np.ndarray:
    """[N, length, dim] float32 for N prompts."""
    return encoder.encode_each(self.embed, prompts, self.length, self.dim)


def write_precomputed(path: str | os.PathLike, embeddings: Mapping[str, np.ndarray],
                      dtype=np.float16) -> str:
  """Writes ``{prompt: [L, E]}`` as ``.safetensors`` or ``.npz``, trimmed to each prompt's tokens.

  Raises:
    ValueError: an unsupported suffix or an embedding that is not [L, E].
  """
  path = os.fspath(path)
  if not path.endswith(SUFFIXES):
    raise ValueError(f"{path}: expected a {' / '.join(SUFFIXES)} path")
  arrays = {}
  for prompt, emb in embeddings.items():
    emb = np.asarray(emb)
    if emb.ndim != 2:
      raise ValueError(f"write_precomputed({path}): prompt {prompt!r} embedding has shape "
                       f"{emb.shape}, expected [L, E]")
    # Keep at least one row so the width survives for all-zero (empty) prompts.
    arrays[prompt] = np.ascontiguousarray(emb[: max(encoder.prompt_length(emb), 1)].astype(dtype))
  with atomic.atomic_path(path) as tmp:
    if path.endswith(".safetensors"):
      from safetensors.numpy import save_file  # pylint: disable=import-outside-toplevel

      save_file(arrays, tmp)
    else:
      with open(tmp, "wb") as f:
        np.savez(f, **arrays)
  return path
