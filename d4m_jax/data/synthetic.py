"""A synthetic latent-video dataset with learnable structure, for CPU runs and tests.

Each clip is a few Gaussian blobs moving at constant velocity through a [T, H, W, 16] latent,
each blob with its own 16-channel colour; the text embedding encodes the blobs' velocities (a
fixed random projection, zero-padded like T5 prompts). Future frames are therefore predictable
from the first frame plus the text, which is exactly what a Video2World model must learn, so the
denoising loss falls measurably within tens of steps on a tiny DiT. Values are roughly unit
variance, like normalised Wan2.1 latents.

``batch(step)`` is a pure function of (seed, step): resuming at step k reproduces the batches an
uninterrupted run would have seen.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class SyntheticLatentVideos:
  """Deterministic synthetic batches ``{"latent": [B, T, H, W, C], "text": [B, X, E]}``.

  Attributes:
    batch_size: global batch B.
    frames: latent frames T.
    height: latent height H.
    width: latent width W.
    channels: latent channels C (16).
    text_tokens: X, text sequence length (T5 uses 512).
    text_dim: E, text embedding width (T5-11B: 1024).
    prompt_tokens: tokens that carry content; the rest are zero, as in T5 padding.
    num_blobs: moving blobs per clip.
    seed: dataset seed.
  """

  batch_size: int = 2
  frames: int = 4
  height: int = 16
  width: int = 16
  channels: int = 16
  text_tokens: int = 16
  text_dim: int = 32
  prompt_tokens: int = 4
  num_blobs: int = 3
  seed: int = 0

  def __post_init__(self):
    if self.prompt_tokens > self.text_tokens:
      raise ValueError(
        f"prompt_tokens {self.prompt_tokens} > text_tokens {self.text_tokens}"
      )

  def _projection(self) -> np.ndarray:
    # Fixed (seed-only) map from blob parameters to text tokens.
    rng = np.random.default_rng([self.seed, 7])
    return rng.normal(size=(self.num_blobs * 4, self.prompt_tokens * self.text_dim)) / 2.0

  def batch(self, step: int) -> dict[str, np.ndarray]:
    """The global batch of ``step`` (float32 NumPy arrays)."""
    rng = np.random.default_rng([self.seed, int(step)])
    b, t, h, w, c, k = (
      self.batch_size, self.frames, self.height, self.width, self.channels, self.num_blobs,
    )
    pos = rng.uniform(0.2, 0.8, size=(b, k, 2))  # blob centre at frame 0, in [0, 1]^2
    vel = rng.uniform(-0.25, 0.25, size=(b, k, 2)) / max(t - 1, 1)  # per-frame displacement
    colour = rng.normal(size=(b, k, c))
    width = 0.12
    ys, xs = np.linspace(0, 1, h), np.linspace(0, 1, w)
    frames = np.arange(t)
    centre = pos[:, None] + vel[:, None] * frames[None, :, None, None]  # [B, T, K, 2]
    dy = ys[None, None, None, :, None] - centre[..., 0][..., None, None]
    dx = xs[None, None, None, None, :] - centre[..., 1][..., None, None]
    amp = np.exp(-(dy**2 + dx**2) / (2 * width**2))  # [B, T, K, H, W]
    latent = np.einsum("btkhw,bkc->bthwc", amp, colour)
    latent = latent / np.sqrt(np.mean(latent**2) + 1e-6)
    params = np.concatenate([vel * (t - 1) * 4, pos - 0.5], axis=-1).reshape(b, k * 4)
    text = np.zeros((b, self.text_tokens, self.text_dim))
    text[:, : self.prompt_tokens] = (params @ self._projection()).reshape(
      b, self.prompt_tokens, self.text_dim
    )
    return {"latent": latent.astype(np.float32), "text": text.astype(np.float32)}
