"""A deterministic, download-free text encoder: hashed word, context and character n-grams.

Each token of the lower-cased prompt (runs of letters / digits, or single punctuation marks) gets
the sum of fixed random vectors of its features: the word itself, its character trigrams
(``<pick>`` -> ``<pi``, ``pic``, ``ick``, ``ck>``, so related word forms share directions), the
(previous, word) and (word, next) pairs (word order) and its position. A feature's vector is a
standard normal draw seeded by ``seed`` and a BLAKE2 hash of the feature, so it is the same in
every process and on every machine with no table to store. Token vectors are scaled to unit RMS;
positions past the prompt (and past ``length``: longer prompts are truncated, like T5) are zero.

This is not a language model: it gives every distinct instruction (up to case and spacing) its own
stable embedding in the T5 layout, which is what the world model needs to tell tasks apart when no
T5-11B embeddings are available.
"""

from __future__ import annotations

import functools
import hashlib
import re
from typing import Sequence

import numpy as np

from d4m_jax.text import encoder

_TOKEN = re.compile(r"[a-z0-9]+|[^\sa-z0-9]")
# Feature weights: the word dominates; context, spelling and position refine it.
_W_WORD, _W_CHARS, _W_CONTEXT, _W_POSITION = 1.0, 0.5, 0.5, 0.25


def tokenize(prompt: str) -> list[str]:
  """Lower-cased word / number / punctuation tokens of a prompt."""
  return _TOKEN.findall(prompt.lower())


@functools.lru_cache(maxsize=65536)
def _feature_vector(seed: int, dim: int, feature: str) -> np.ndarray:
  digest = hashlib.blake2b(feature.encode(), digest_size=16).digest()
  words = np.frombuffer(digest, np.uint32)
  vec = np.random.default_rng([seed, *words.tolist()]).standard_normal(dim).astype(np.float32)
  vec.setflags(write=False)
  return vec


class HashTextEncoder:
  """Deterministic hashed-feature embeddings in the Cosmos T5 layout [N, length, dim]."""

  def __init__(self, length: int = encoder.COSMOS_TEXT_LENGTH, dim: int = encoder.COSMOS_TEXT_DIM,
               seed: int = 0):
    """Args:
      length: L, tokens per embedding (T5: 512).
      dim: E, embedding width (T5-11B: 1024).
      seed: selects the random feature vectors.
    """
    if length < 1 or dim < 1:
      raise ValueError(f"HashTextEncoder: length and dim must be >= 1, got {length}, {dim}")
    self.length, self.dim, self.seed = int(length), int(dim), int(seed)

  def _vec(self, feature: str) -> np.ndarray:
    return _feature_vector(self.seed, self.dim, feature)

  def embed(self, prompt: str) -> np.ndarray:
    """One prompt's [length, dim] float32 embedding."""
    tokens = tokenize(prompt)[: self.length]
    out = np.zeros((self.length, self.dim), np.float32)
    for j, tok in enumerate(tokens):
      prev = tokens[j - 1] if j else "<s>"
      nxt = tokens[j + 1] if j + 1 < len(tokens) else "</s>"
      padded = f"<{tok}>"
      grams = [padded[i : i + 3] for i in range(max(len(padded) - 2, 1))]
      v = _W_WORD * self._vec(f"w:{tok}")
      v = v + _W_CHARS / np.sqrt(len(grams)) * sum(self._vec(f"c:{g}") for g in grams)
      v = v + _W_CONTEXT * (self._vec(f"l:{prev}|{tok}") + self._vec(f"r:{tok}|{nxt}"))
      v = v + _W_POSITION * self._vec(f"p:{j}")
      out[j] = v / np.sqrt(np.mean(v * v))
    return out

  def encode(self, prompts: Sequence[str]) -> np.ndarray:
    """[N, length, dim] float32 for N prompts (an empty prompt is all zeros)."""
    return encoder.encode_each(self.embed, prompts, self.length, self.dim)
