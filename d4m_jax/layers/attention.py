"""Attention for the video DiT: one kernel switch and exact context parallelism.

Kernel: ``jax.nn.dot_product_attention`` with ``implementation="cudnn"`` (flash attention) on GPU
for bf16/fp16, the XLA path elsewhere; ``attention_impl`` in the config overrides "auto".

Context parallelism. Tokens are flattened T-outermost and split contiguously over latent time on
the ``context`` mesh axis, so a device holds whole frames. Self-attention is made exact with a
``shard_map``:

* ``ulysses`` (default, upstream's ``minimal_a2a``): an all-to-all turns the sequence-split
  [b, S/cp, N, K] q/k/v into head-split [b, S, N/cp, K], full-length local flash attention runs on
  N/cp heads, and a second all-to-all restores the sequence split. Communication is O(S·D/cp)
  per device in each direction and the kernel sees the whole sequence, which is what cuDNN is
  fastest at; it needs N % cp == 0 (16 heads: cp in {1, 2, 4, 8, 16}).
* ``allgather``: K and V are all-gathered along the sequence and each device attends its local
  queries to all keys. Any head count works, at O(S·D) K/V memory per device.

Cross-attention needs no exchange (text K/V are replicated), but it also runs inside a
``shard_map`` under a mesh so that the cuDNN custom call always sees local shapes.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import nnx
from jax.ad_checkpoint import checkpoint_name

from d4m_jax import sharding as shd
from d4m_jax.layers.embeddings import apply_rope
from d4m_jax.layers.linear import dense, rms_norm

ATTN_OUT_NAME = "attn_out"  # checkpoint_name of the XLA-path attention output
QKV_NAMES = ("query", "key", "value")  # checkpoint_names of post-RoPE q, k, v


def resolve_impl(impl: str, dtype) -> str:
  """Maps "auto" to "cudnn" on GPU for half-precision inputs, else "xla"."""
  if impl != "auto":
    return impl
  half = jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))
  return "cudnn" if jax.default_backend() == "gpu" and half else "xla"


def dot_product_attention(q: jax.Array, k: jax.Array, v: jax.Array, impl: str) -> jax.Array:
  """Unmasked softmax attention with scale 1/sqrt(K).

  Args:
    q: [B, Sq, N, K]; k, v: [B, Skv, N, K].
    impl: "auto", "xla" or "cudnn".

  Returns:
    [B, Sq, N, K] in q's dtype.
  """
  impl = resolve_impl(impl, q.dtype)
  out = jax.nn.dot_product_attention(q, k, v, implementation=None if impl == "xla" else impl)
  if impl == "xla":
    # The cuDNN output is saved by the remat policy through its primitive; name the XLA one.
    out = checkpoint_name(out, ATTN_OUT_NAME)
  return out


def _local_spec(mesh, rules, shape, seq_axis_name):
  spec = shd.logical_to_spec((shd.BATCH, seq_axis_name, shd.ACT_HEADS, None), rules, mesh)
  return shd._divisible_spec(spec, shape, mesh)


def attention(
  q: jax.Array, k: jax.Array, v: jax.Array, *, impl: str, cp_mode: str, self_attention: bool
) -> jax.Array:
  """Attention that stays exact and local-shaped under the ambient ``shd.use_mesh`` mesh.

  Args:
    q: [B, Sq, N, K]; k, v: [B, Skv, N, K]. For self-attention Sq = Skv = S, split over
      ``context`` (T outermost); for cross-attention k, v are replicated text tokens.
    impl: kernel choice (``resolve_impl``).
    cp_mode: "ulysses" or "allgather" (module docstring).
    self_attention: whether k, v are sequence-sharded like q.

  Returns:
    [B, Sq, N, K] sharded like q.
  """
  ctx = shd.current_mesh()
  if ctx is None or ctx[0].size == 1:
    return dot_product_attention(q, k, v, impl)
  mesh, rules = ctx
  q_spec = _local_spec(mesh, rules, q.shape, shd.LENGTH)
  kv_spec = q_spec if self_attention else _local_spec(mesh, rules, k.shape, None)
  cp_axis = q_spec[1]
  if isinstance(cp_axis, tuple):
    raise ValueError(f"attention: the sequence may be split over one mesh axis, got {cp_axis}")
  cp = mesh.shape[cp_axis] if cp_axis is not None else 1
  if self_attention and cp > 1 and q.shape[1] % cp:
    raise ValueError(f"attention: {q.shape[1]} tokens not divisible by context size {cp}")

  def local(q, k, v):
    if not (self_attention and cp > 1):
      return dot_product_attention(q, k, v, impl)
    if cp_mode == "ulysses":
      if q.shape[2] % cp:
        raise ValueError(
          f"Ulysses context parallelism needs local heads ({q.shape[2]}) divisible by the "
          f"context size ({cp}); use context_parallel='allgather'"
        )
      a2a = functools.partial(jax.lax.all_to_all, axis_name=cp_axis, tiled=True)
      q, k, v = (a2a(x, split_axis=2, concat_axis=1) for x in (q, k, v))
      out = dot_product_attention(q, k, v, impl)
      return a2a(out, split_axis=1, concat_axis=2)
    if cp_mode == "allgather":
      k, v = (jax.lax.all_gather(x, cp_axis, axis=1, tiled=True) for x in (k, v))
      return dot_product_attention(q, k, v, impl)
    raise ValueError(f"unknown context_parallel mode {cp_mode!r}")

  return jax.shard_map(
    local, mesh=mesh, in_specs=(q_spec, kv_spec, kv_spec), out_specs=q_spec, check_vma=False
  )(q, k, v)


class Attention(nnx.Module):
  """Self- or cross-attention block of ``MiniTrainDIT`` (QK RMSNorm, RoPE in self-attn only).

  Parameters (Flax kernels [in, out]): ``q_proj`` [D, D], ``k_proj``/``v_proj`` [D or E, D],
  ``output_proj`` [D, D], ``q_norm``/``k_norm`` scale [K]. No biases, no value norm.
  """

  def __init__(self, cfg, context_dim: int | None, *, rngs: nnx.Rngs):
    d, kv_in = cfg.model_channels, context_dim or cfg.model_channels
    kw = dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype, rngs=rngs)
    kv_axis = shd.EMBED if context_dim is None else shd.CONTEXT_EMBED
    self.q_proj = dense(d, d, (shd.EMBED, shd.HEADS), **kw)
    self.k_proj = dense(kv_in, d, (kv_axis, shd.HEADS), **kw)
    self.v_proj = dense(kv_in, d, (kv_axis, shd.HEADS), **kw)
    self.output_proj = dense(d, d, (shd.HEADS, shd.EMBED), **kw)
    self.q_norm = rms_norm(cfg.head_dim, (shd.KV,), eps=cfg.norm_eps, **kw)
    self.k_norm = rms_norm(cfg.head_dim, (shd.KV,), eps=cfg.norm_eps, **kw)
    self.num_heads = cfg.num_heads
    self.head_dim = cfg.head_dim
    self.is_self = context_dim is None
    self.impl = cfg.attention_impl
    self.cp_mode = cfg.context_parallel

  def __call__(self, x: jax.Array, context: jax.Array | None = None, rope=None) -> jax.Array:
    """Args: x [B, S, D]; context [B, X, E] (cross-attention); rope [S, K] fp32 angles.

    Returns: [B, S, D].
    """
    b, s, _ = x.shape
    ctx = x if self.is_self else context
    heads = (shd.BATCH, shd.LENGTH if self.is_self else shd.TEXT_LENGTH, shd.ACT_HEADS, None)
    q = self.q_norm(self.q_proj(x).reshape(b, s, self.num_heads, self.head_dim))
    k = self.k_norm(self.k_proj(ctx).reshape(b, ctx.shape[1], self.num_heads, self.head_dim))
    v = self.v_proj(ctx).reshape(b, ctx.shape[1], self.num_heads, self.head_dim)
    if self.is_self:
      q, k = apply_rope(q, rope), apply_rope(k, rope)
      q, k, v = (
        checkpoint_name(a, n) for a, n in zip((q, k, v), QKV_NAMES)
      )
    q = shd.constrain(q, (shd.BATCH, shd.LENGTH, shd.ACT_HEADS, None))
    k, v = shd.constrain(k, heads), shd.constrain(v, heads)
    out = attention(q, k, v, impl=self.impl, cp_mode=self.cp_mode, self_attention=self.is_self)
    return self.output_proj(out.reshape(b, s, -1))
