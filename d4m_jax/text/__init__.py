"""Text conditioning: instruction -> [L, 1024] cross-attention embeddings (Cosmos T5 layout)."""

from d4m_jax.text.encoder import (
  COSMOS_TEXT_DIM, COSMOS_TEXT_LENGTH, TextEncoder, make_text_encoder, prompt_length,
)
from d4m_jax.text.hash_encoder import HashTextEncoder
from d4m_jax.text.precomputed import PrecomputedTextEncoder, write_precomputed

__all__ = [
  "COSMOS_TEXT_DIM", "COSMOS_TEXT_LENGTH", "HashTextEncoder", "PrecomputedTextEncoder",
  "TextEncoder", "make_text_encoder", "prompt_length", "write_precomputed",
]
