"""Patch embedding layout and unpatchify in the upstream flattening orders.

Upstream (PyTorch, [B, C, T, H, W]) patchifies with
``b c (t r) (h m) (w n) -> b t h w (c r m n)``: the channel is the *slowest* axis of a patch's
feature vector. Unpatchify is ``B T H W (p1 p2 t C) -> B C (T t) (H p1) (W p2)``: the channel is
the *fastest* axis. Keeping both orders lets upstream weights load without any permutation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def patchify(x: jax.Array, p: int, pt: int) -> jax.Array:
  """Flattens patches channel-slowest.

  Args:
    x: [B, T, H, W, C] channels-last video.
    p: spatial patch size; pt: temporal patch size.

  Returns:
    [B, T/pt, H/p, W/p, C·pt·p·p] with feature index ``((c·pt + r)·p + m)·p + n``.
  """
  b, t, h, w, c = x.shape
  x = x.reshape(b, t // pt, pt, h // p, p, w // p, p, c)
  # -> b, t', h', w', c, r, m, n
  x = jnp.transpose(x, (0, 1, 3, 5, 7, 2, 4, 6))
  return x.reshape(b, t // pt, h // p, w // p, c * pt * p * p)


def unpatchify(x: jax.Array, p: int, pt: int, c: int) -> jax.Array:
  """Inverse layout of the final layer, channel-fastest.

  Args:
    x: [B, T', H', W', p·p·pt·C] with feature index ``((p1·p + p2)·pt + r)·C + c``.

  Returns:
    [B, T'·pt, H'·p, W'·p, C].
  """
  b, t, h, w, _ = x.shape
  x = x.reshape(b, t, h, w, p, p, pt, c)
  # -> b, t', r, h', p1, w', p2, c
  x = jnp.transpose(x, (0, 1, 6, 2, 4, 3, 5, 7))
  return x.reshape(b, t * pt, h * p, w * p, c)
