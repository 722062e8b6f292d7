"""Rectified flow written in EDM form: the Cosmos-Predict2 preconditioning.

The diffusion state is ``x_sigma = x0 + sigma * eps`` with ``sigma_data = 1``
(shared/specs/cosmos_dit.md section 5). With ``t = sigma / (1 + sigma)``:

  c_skip = 1 / (1 + sigma) = 1 - t      c_out   = -sigma / (1 + sigma) = -t
  c_in   = 1 / (1 + sigma) = 1 - t      c_noise = t  in (0, 1), not x1000

so the network input ``c_in * x_sigma = (1 - t) x0 + t eps`` is the
rectified-flow interpolant, and ``x0 = c_skip x_sigma + c_out F`` makes the raw
network output ``F`` a velocity ``eps - x0``.

All functions are pure and jittable. ``sigma`` is one noise level per sample,
shape [B]; latents are channels-last [B, T, H, W, C].
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp

LATENT_NDIM = 5  # [B, T, H, W, C]


class Preconditioning(NamedTuple):
  """The four EDM coefficients for one sigma array (each has sigma's shape)."""

  c_skip: jax.Array
  c_out: jax.Array
  c_in: jax.Array
  c_noise: jax.Array


def sigma_to_t(sigma: jax.Array) -> jax.Array:
  """Rectified-flow time ``t = sigma / (1 + sigma)`` (also ``c_noise``), any shape."""
  return sigma / (1.0 + sigma)


def t_to_sigma(t: jax.Array) -> jax.Array:
  """Inverse of ``sigma_to_t``: ``sigma = t / (1 - t)`` for t in [0, 1)."""
  return t / (1.0 - t)


def rf_preconditioning(sigma: jax.Array) -> Preconditioning:
  """EDM coefficients of ``RectifiedFlowScaling`` (sigma_data = 1).

  Args:
    sigma: noise levels, any shape (usually [B]), float32, > 0.

  Returns:
    ``Preconditioning`` whose fields have ``sigma``'s shape and dtype.
  """
  t = sigma_to_t(sigma)
  one_minus_t = 1.0 / (1.0 + sigma)  # computed directly: 1 - t loses digits at large sigma
  return Preconditioning(c_skip=one_minus_t, c_out=-t, c_in=one_minus_t, c_noise=t)


def check_latent(x: jax.Array, name: str) -> None:
  """Raises if ``x`` is not a floating [B, T, H, W, C] latent (static check).

  Args:
    x: the array to check.
    name: the argument name used in the error message.

  Raises:
    ValueError: wrong rank or a non-floating dtype.
  """
  if x.ndim != LATENT_NDIM:
    raise ValueError(f"{name} must be a [B, T, H, W, C] latent, got shape {tuple(x.shape)}")
  if not jnp.issubdtype(x.dtype, jnp.floating):
    raise ValueError(f"{name} must be floating point, got dtype {x.dtype}")


def check_sigma(sigma: jax.Array, batch_size: int, name: str = "sigma") -> None:
  """Raises unless ``sigma`` has shape [batch_size] (one level per sample).

  Raises:
    ValueError: if the shape is not ``(batch_size,)``.
  """
  if tuple(jnp.shape(sigma)) != (batch_size,):
    raise ValueError(
      f"{name} must have shape [B] = ({batch_size},), one noise level per sample; "
      f"got {tuple(jnp.shape(sigma))}"
    )


def expand_sigma(sigma: jax.Array, ndim: int = LATENT_NDIM) -> jax.Array:
  """Reshapes per-sample values [B] to [B, 1, ..., 1] with ``ndim`` axes for broadcasting."""
  return jnp.reshape(sigma, (-1,) + (1,) * (ndim - 1))


def standard_normal(
  rng: jax.Array, shape: Sequence[int], dtype: jnp.dtype = jnp.float32
) -> jax.Array:
  """Standard normal noise of ``shape``, drawn as a flat vector and reshaped.

  The values equal ``jax.random.normal(rng, shape, dtype)`` under the default
  partitionable threefry (its counters are laid out flat). The flat draw exists
  because XLA-CPU with ``--xla_cpu_use_fusion_emitters=false`` (which the MJX
  tests need) compiles some rank-5 draws pathologically slowly: 18 s for
  [3, 2, 4, 4, 16] against 0.4 s flat, measured on the 2-core dev machine.
  """
  shape = tuple(int(d) for d in shape)
  return jax.random.normal(rng, (math.prod(shape),), dtype).reshape(shape)


def add_noise(x0: jax.Array, sigma: jax.Array, eps: jax.Array) -> jax.Array:
  """Noising ``x_sigma = x0 + sigma * eps``.

  Args:
    x0: clean latent [B, T, H, W, C].
    sigma: noise level per sample [B].
    eps: standard normal noise, same shape as ``x0``.

  Returns:
    x_sigma [B, T, H, W, C], dtype of ``x0``.
  """
  check_latent(x0, "x0")
  check_sigma(sigma, x0.shape[0])
  if eps.shape != x0.shape:
    raise ValueError(f"eps shape {tuple(eps.shape)} must equal x0 shape {tuple(x0.shape)}")
  return x0 + expand_sigma(sigma).astype(x0.dtype) * eps


def x0_from_velocity(x_sigma: jax.Array, sigma: jax.Array, net_out: jax.Array) -> jax.Array:
  """Denoised estimate ``x0 = c_skip * x_sigma + c_out * F``.

  Args:
    x_sigma: noisy latent [B, T, H, W, C].
    sigma: noise level per sample [B].
    net_out: raw network output F (a velocity eps - x0), same shape as ``x_sigma``.

  Returns:
    x0 estimate [B, T, H, W, C].
  """
  pre = rf_preconditioning(expand_sigma(sigma).astype(x_sigma.dtype))
  return pre.c_skip * x_sigma + pre.c_out * net_out


def velocity_from_x0(x_sigma: jax.Array, sigma: jax.Array, x0: jax.Array) -> jax.Array:
  """Inverse of ``x0_from_velocity``: the F that yields ``x0`` at ``x_sigma``.

  ``F = (c_skip * x_sigma - x0) / t``; undefined at sigma = 0.
  """
  pre = rf_preconditioning(expand_sigma(sigma).astype(x_sigma.dtype))
  return (pre.c_skip * x_sigma - x0) / pre.c_noise


def velocity_target(x0: jax.Array, eps: jax.Array) -> jax.Array:
  """The rectified-flow velocity ``eps - x0`` that F is trained to predict."""
  return eps - x0


def eps_from_x0(x_sigma: jax.Array, x0: jax.Array, sigma: jax.Array) -> jax.Array:
  """Noise estimate ``eps = (x_sigma - x0) / sigma``; sigma [B] must be > 0."""
  return (x_sigma - x0) / expand_sigma(sigma).astype(x_sigma.dtype)
