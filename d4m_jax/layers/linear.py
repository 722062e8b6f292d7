"""Bias-free linear layers with the upstream initialisation, and affine-free LayerNorm.

Every Linear of the Cosmos DiT is bias-free and initialised from a normal truncated at +-3 sigma
with sigma = 1 / sqrt(fan_in) (``cosmos_dit.md`` section 4); AdaLN-LoRA up-projections start at
zero. Kernels are stored Flax-style ``[in, out]`` (PyTorch ``weight`` is the transpose).
"""

from __future__ import annotations

import math
from typing import Sequence

import jax
import jax.numpy as jnp
from flax import nnx


def trunc_normal_init(fan_in: int):
  """Truncated normal (+-3 sigma) with sigma = 1 / sqrt(fan_in), as ``nn.init.trunc_normal_``."""
  return jax.nn.initializers.truncated_normal(stddev=1.0 / math.sqrt(fan_in), lower=-3.0, upper=3.0)


def dense(
  in_features: int,
  out_features: int,
  axes: Sequence[str | None],
  *,
  dtype,
  param_dtype,
  rngs: nnx.Rngs,
  zero_init: bool = False,
) -> nnx.Linear:
  """A bias-free ``nnx.Linear`` whose kernel carries logical axis names ``axes``.

  Args:
    in_features: fan-in.
    out_features: fan-out.
    axes: logical names of the kernel's (in, out) axes, see ``d4m_jax.sharding``.
    dtype: compute dtype (inputs and kernel are cast to it).
    param_dtype: storage dtype of the kernel.
    rngs: initialisation randomness.
    zero_init: start from zeros (AdaLN-LoRA up-projections).
  """
  init = jax.nn.initializers.zeros if zero_init else trunc_normal_init(in_features)
  return nnx.Linear(
    in_features,
    out_features,
    use_bias=False,
    dtype=dtype,
    param_dtype=param_dtype,
    kernel_init=nnx.with_partitioning(init, tuple(axes), eager_sharding=False),
    rngs=rngs,
  )


def layer_norm(x: jax.Array, eps: float) -> jax.Array:
  """Affine-free LayerNorm over the last axis; statistics in fp32, output in ``x.dtype``."""
  xf = x.astype(jnp.float32)
  mean = jnp.mean(xf, axis=-1, keepdims=True)
  var = jnp.mean(jnp.square(xf - mean), axis=-1, keepdims=True)
  return ((xf - mean) * jax.lax.rsqrt(var + eps)).astype(x.dtype)


def rms_norm(features: int, axes: Sequence[str | None], *, eps, dtype, param_dtype, rngs):
  """An ``nnx.RMSNorm`` with a ones-initialised scale carrying logical axis names."""
  return nnx.RMSNorm(
    features,
    epsilon=eps,
    dtype=dtype,
    param_dtype=param_dtype,
    scale_init=nnx.with_partitioning(jax.nn.initializers.ones, tuple(axes), eager_sharding=False),
    rngs=rngs,
  )
