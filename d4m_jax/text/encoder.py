"""The text-encoder interface: instructions -> zero-padded [N, L, E] cross-attention embeddings.

Cosmos-Predict2 conditions on T5-11B ``last_hidden_state`` with L = 512 tokens and E = 1024,
positions at or past the prompt length set to zero (``cosmos_dit.md`` section 10). Every encoder
here returns that layout as host float32 NumPy arrays, so callers (pre-tokenization, evaluation)
need not know which encoder produced them.
"""

from __future__ import annotations

from typing import Any, Callable, Protocol, Sequence

import numpy as np

COSMOS_TEXT_LENGTH = 512  # T5 max_length in Cosmos-Predict2
COSMOS_TEXT_DIM = 1024  # T5-11B hidden size, the DiT's crossattn_emb_channels


class TextEncoder(Protocol):
  """``encode(prompts) -> float32 [N, length, dim]``, zeros past each prompt's tokens."""

  length: int
  dim: int

  def encode(self, prompts: Sequence[str]) -> np.ndarray: ...


def prompt_length(embedding: np.ndarray) -> int:
  """Tokens before the zero padding of one [L, E] embedding (index of the last nonzero row + 1)."""
  nonzero = np.flatnonzero(np.any(embedding != 0, axis=-1))
  return int(nonzero[-1]) + 1 if nonzero.size else 0


def encode_each(embed: Callable[[str], np.ndarray], prompts: Sequence[str], length: int,
                dim: int) -> np.ndarray:
  """Stacks ``embed(p)`` ([length, dim]) of every prompt into [N, length, dim] float32.

  Raises:
    TypeError: ``prompts`` is a single string (a common slip that would encode its characters).
  """
  if isinstance(prompts, str):
    raise TypeError("encode takes a sequence of prompts, not one string")
  out = np.zeros((len(prompts), length, dim), np.float32)
  for n, p in enumerate(prompts):
    out[n] = embed(p)
  return out


def make_text_encoder(kind: str, **kwargs: Any) -> TextEncoder:
  """``"hash"`` -> ``HashTextEncoder(**kwargs)``; ``"precomputed"`` -> ``PrecomputedTextEncoder``.

  Raises:
    ValueError: unknown kind.
  """
  # Imported here: both modules import this one for the constants.
  from d4m_jax.text import hash_encoder, precomputed  # pylint: disable=import-outside-toplevel

  if kind == "hash":
    return hash_encoder.HashTextEncoder(**kwargs)
  if kind == "precomputed":
    return precomputed.PrecomputedTextEncoder(**kwargs)
  raise ValueError(f"unknown text encoder kind {kind!r}; expected 'hash' or 'precomputed'")
