"""Timestep sinusoids and the 3D rotary position embedding of Cosmos-Predict2.

Both follow ``cosmos_dit.md`` section 3 exactly: the sinusoid is ``[cos, sin]`` (cos first) with
``freq_i = exp(-ln(1e4) * i / (D/2))``; RoPE splits the head dim K into
``dim_h = dim_w = (K // 6) * 2`` and ``dim_t = K - 2 * dim_h``, uses NTK-scaled bases
``theta_x = 1e4 * r_x ** (dim_x / (dim_x - 2))``, lays the per-token angles out as
``[t, h, w, t, h, w]`` and is applied in the non-interleaved rotate-half form.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def timestep_sinusoid(timesteps: jax.Array, dim: int, dtype=jnp.bfloat16) -> jax.Array:
  """Sinusoidal embedding of per-frame timesteps, cos first.

  Upstream casts the timesteps to the compute dtype before the sinusoid and computes the
  sinusoid itself in fp32; we do the same so bf16 rounding of t matches.

  Args:
    timesteps: [B, T] c_noise values t = sigma / (1 + sigma) in (0, 1).
    dim: D, the embedding width (even).
    dtype: output dtype (and the dtype t is rounded to first).

  Returns:
    [B, T, D] array ``[cos(t * f), sin(t * f)]`` in ``dtype``.
  """
  half = dim // 2
  exponent = -math.log(10000.0) * jnp.arange(half, dtype=jnp.float32) / half
  t = timesteps.astype(dtype).astype(jnp.float32)
  emb = t[..., None] * jnp.exp(exponent)
  return jnp.concatenate([jnp.cos(emb), jnp.sin(emb)], axis=-1).astype(dtype)


def rope_axis_dims(head_dim: int) -> tuple[int, int, int]:
  """Returns (dim_t, dim_h, dim_w) of the 3D RoPE split of ``head_dim``."""
  dim_h = (head_dim // 6) * 2
  return head_dim - 2 * dim_h, dim_h, dim_h


def rope_theta(dim: int, extrapolation_ratio: float) -> float:
  """NTK-scaled RoPE base of one axis."""
  return 10000.0 * extrapolation_ratio ** (dim / (dim - 2))


def _axis_freqs(dim: int, ratio: float) -> jax.Array:
  # Upstream computes `1 / theta ** (arange(0, dim, 2) / dim)` in fp32.
  rng = jnp.arange(0, dim, 2, dtype=jnp.float32) / dim
  return 1.0 / jnp.power(jnp.float32(rope_theta(dim, ratio)), rng)


def rope_angles(
  t: int,
  h: int,
  w: int,
  head_dim: int,
  ratios: tuple[float, float, float],
  t_offset: int | jax.Array = 0,
) -> jax.Array:
  """The fp32 RoPE angle table of a T x H x W token grid.

  Args:
    t, h, w: grid size in tokens (latent frames, patch rows, patch columns).
    head_dim: K.
    ratios: (t, h, w) NTK extrapolation ratios.
    t_offset: position of the first frame (for context-parallel shards built locally).

  Returns:
    [T * H * W, K] angles; tokens flattened T outermost, the K axis laid out as
    ``[t, h, w, t, h, w]`` so channel j pairs with j + K/2.
  """
  dim_t, dim_h, dim_w = rope_axis_dims(head_dim)
  rt, rh, rw = ratios
  ang_t = (jnp.arange(t, dtype=jnp.float32) + t_offset)[:, None] * _axis_freqs(dim_t, rt)
  ang_h = jnp.arange(h, dtype=jnp.float32)[:, None] * _axis_freqs(dim_h, rh)
  ang_w = jnp.arange(w, dtype=jnp.float32)[:, None] * _axis_freqs(dim_w, rw)
  grid = jnp.concatenate(
    [
      jnp.broadcast_to(ang_t[:, None, None, :], (t, h, w, dim_t // 2)),
      jnp.broadcast_to(ang_h[None, :, None, :], (t, h, w, dim_h // 2)),
      jnp.broadcast_to(ang_w[None, None, :, :], (t, h, w, dim_w // 2)),
    ],
    axis=-1,
  ).reshape(t * h * w, head_dim // 2)
  return jnp.concatenate([grid, grid], axis=-1)


def apply_rope(x: jax.Array, angles: jax.Array) -> jax.Array:
  """Rotate-half RoPE: ``x * cos + rotate_half(x) * sin``, computed in fp32.

  Args:
    x: [B, S, N, K] queries or keys.
    angles: [S, K] fp32 angles (``rope_angles``).

  Returns:
    [B, S, N, K] in ``x.dtype``.
  """
  xf = x.astype(jnp.float32)
  x1, x2 = jnp.split(xf, 2, axis=-1)
  rotated = jnp.concatenate([-x2, x1], axis=-1)
  cos = jnp.cos(angles)[None, :, None, :]
  sin = jnp.sin(angles)[None, :, None, :]
  return (xf * cos + rotated * sin).astype(x.dtype)
