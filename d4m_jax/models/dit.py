"""The Cosmos-Predict2 Video2World / Text2Image diffusion transformer in Flax NNX.

``DiT`` reproduces ``MiniTrainDIT`` / ``MinimalV1LVGDiT`` (``cosmos_dit.md`` sections 2-4): patch
embedding of [16 latent + condition mask + padding mask] channels (channel-slowest flattening),
the cos-first timestep sinusoid with AdaLN-LoRA (one shared 3·D term from the t-embedder plus a
per-sublayer LoRA, per-latent-frame shift/scale/gate), blocks of self-attention (QK RMSNorm, 3D
RoPE), unmasked cross-attention to the text tokens and an exact-GELU MLP, then the final layer
and unpatchify (channel-fastest).

Block parameters are stacked along a leading ``layers`` axis (``nnx.vmap`` at construction) and
run either with ``lax.scan`` or unrolled over the same storage, each block optionally under
``jax.checkpoint`` with a named policy. Use it functionally::

  model = DiT(cfg, rngs=nnx.Rngs(0))
  graphdef, params = nnx.split(model)
  out = apply(graphdef, params, x, timesteps, text, condition_mask)   # pure, jittable
"""

from __future__ import annotations

import math
from typing import Sequence

import jax
import jax.numpy as jnp
from flax import nnx
from jax.ad_checkpoint import checkpoint_name

from d4m_jax import sharding as shd
from d4m_jax.layers.attention import QKV_NAMES, ATTN_OUT_NAME, Attention
from d4m_jax.layers.embeddings import rope_angles, timestep_sinusoid
from d4m_jax.layers.linear import dense, layer_norm, rms_norm
from d4m_jax.layers.patchify import patchify, unpatchify
from d4m_jax.models.dit_config import DiTConfig

_CUDNN_FWD = "dot_product_attention_fwd_wrapper"  # cuDNN flash-attention forward primitive
RESIDUAL_NAME = "residual"  # checkpoint_name of the residual stream after each sublayer
MLP_HIDDEN_NAME = "mlp_hidden"  # checkpoint_name of the MLP's pre-GELU [S, 4D] activation


def remat_policy(name: str):
  """The ``jax.checkpoint`` policy of a block, or None for no rematerialisation.

  * ``none``: keep every activation (fastest, most memory).
  * ``full``: keep only the block input; recompute everything in the backward pass.
  * ``dots``: keep matmul outputs without batch dims (the usual transformer compromise).
  * ``save_attention``: keep the flash-attention outputs (cuDNN O and softmax statistics, or the
    XLA path's ``attn_out``) and recompute the rest. At video lengths attention is ~2/3 of the
    block FLOPs, so this avoids the expensive recompute for the memory of one [S, D] tensor.
  * ``save_attention_qkv``: additionally keep post-RoPE q, k, v (no projection recompute).
  * ``save_attention_residual``: attention outputs plus the residual stream after each
    sublayer, so the backward pass needs no output-projection / MLP-out recompute.
  * ``save_attention_qkv_residual``: both of the above.
  * ``save_attention_mlp``: attention outputs plus the MLP's [S, 4D] pre-GELU activation (no
    recompute of the largest matmul, for 4·S·D bf16 bytes per block).
  """
  if name == "none":
    return None
  if name == "full":
    return jax.checkpoint_policies.nothing_saveable
  if name == "dots":
    return jax.checkpoint_policies.dots_with_no_batch_dims_saveable
  extra = {
    "save_attention": (),
    "save_attention_qkv": QKV_NAMES,
    "save_attention_residual": (RESIDUAL_NAME,),
    "save_attention_qkv_residual": QKV_NAMES + (RESIDUAL_NAME,),
    "save_attention_mlp": (MLP_HIDDEN_NAME,),
  }
  if name not in extra:
    raise ValueError(f"unknown remat policy {name!r}")
  names = (ATTN_OUT_NAME,) + extra[name]

  def save_cudnn(prim, *_, **__):
    return str(prim) == _CUDNN_FWD

  return jax.checkpoint_policies.save_from_both_policies(
    jax.checkpoint_policies.save_only_these_names(*names), save_cudnn
  )


class AdaLNModulation(nnx.Module):
  """``Sequential(SiLU, Linear(D, R), Linear(R, n·D))``; the up-projection starts at zero."""

  def __init__(self, cfg: DiTConfig, n_chunks: int, *, rngs: nnx.Rngs):
    kw = dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype, rngs=rngs)
    d, r = cfg.model_channels, cfg.adaln_lora_dim
    self.lora_down = dense(d, r, (shd.EMBED, shd.LORA), **kw)
    self.lora_up = dense(r, n_chunks * d, (shd.LORA, shd.EMBED), zero_init=True, **kw)

  def __call__(self, t_emb: jax.Array) -> jax.Array:
    """[B, T, D] -> [B, T, n·D]."""
    return self.lora_up(self.lora_down(jax.nn.silu(t_emb)))


class MLP(nnx.Module):
  """``GPT2FeedForward``: Linear(D, 4D), exact (erf) GELU, Linear(4D, D)."""

  def __init__(self, cfg: DiTConfig, *, rngs: nnx.Rngs):
    kw = dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype, rngs=rngs)
    self.layer1 = dense(cfg.model_channels, cfg.mlp_channels, (shd.EMBED, shd.MLP), **kw)
    self.layer2 = dense(cfg.mlp_channels, cfg.model_channels, (shd.MLP, shd.EMBED), **kw)

  def __call__(self, x: jax.Array) -> jax.Array:
    h = shd.constrain(self.layer1(x), (shd.BATCH, shd.LENGTH, shd.ACT_MLP))
    h = checkpoint_name(h, MLP_HIDDEN_NAME)
    return self.layer2(jax.nn.gelu(h, approximate=False))


def _modulate(x, shift, scale, eps):
  # x [B, T, P, D]; shift/scale [B, T, 1, D]: per-latent-frame modulation.
  return layer_norm(x, eps) * (1 + scale) + shift


class Block(nnx.Module):
  """One DiT block: three AdaLN-LoRA-modulated residual sublayers."""

  def __init__(self, cfg: DiTConfig, *, rngs: nnx.Rngs):
    self.self_attn = Attention(cfg, None, rngs=rngs)
    self.cross_attn = Attention(cfg, cfg.crossattn_emb_channels, rngs=rngs)
    self.mlp = MLP(cfg, rngs=rngs)
    self.adaln_modulation_self_attn = AdaLNModulation(cfg, 3, rngs=rngs)
    self.adaln_modulation_cross_attn = AdaLNModulation(cfg, 3, rngs=rngs)
    self.adaln_modulation_mlp = AdaLNModulation(cfg, 3, rngs=rngs)
    self.eps = cfg.norm_eps

  def __call__(self, x, t_emb, adaln_lora, text, rope):
    """Args: x [B, T, P, D] (P = H·W tokens per frame); t_emb [B, T, D]; adaln_lora [B, T, 3D];
    text [B, X, E]; rope [S, K]. Returns [B, T, P, D]."""
    b, t, p, d = x.shape

    def sublayer(x, mod, fn):
      shift, scale, gate = jnp.split((mod(t_emb) + adaln_lora)[:, :, None, :], 3, axis=-1)
      h = _modulate(x, shift, scale, self.eps).reshape(b, t * p, d)
      h = shd.constrain(h, (shd.BATCH, shd.LENGTH, shd.ACT_EMBED))
      out = fn(h).reshape(b, t, p, d)
      x = shd.constrain(x + gate * out, (shd.BATCH, shd.TIME, None, shd.ACT_EMBED))
      return checkpoint_name(x, RESIDUAL_NAME)

    x = sublayer(x, self.adaln_modulation_self_attn, lambda h: self.self_attn(h, rope=rope))
    x = sublayer(x, self.adaln_modulation_cross_attn, lambda h: self.cross_attn(h, context=text))
    return sublayer(x, self.adaln_modulation_mlp, self.mlp)


class TimestepEmbedder(nnx.Module):
  """``TimestepEmbedding`` in AdaLN-LoRA mode: sinusoid -> Linear(D, D) -> SiLU -> Linear(D, 3D)."""

  def __init__(self, cfg: DiTConfig, *, rngs: nnx.Rngs):
    kw = dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype, rngs=rngs)
    d = cfg.model_channels
    self.linear_1 = dense(d, d, (shd.EMBED, None), **kw)
    self.linear_2 = dense(d, 3 * d, (None, shd.EMBED), **kw)

  def __call__(self, sincos: jax.Array) -> jax.Array:
    return self.linear_2(jax.nn.silu(self.linear_1(sincos)))


class FinalLayer(nnx.Module):
  """LayerNorm + (shift, scale) AdaLN-LoRA modulation + Linear(D, p·p·t·C_out)."""

  def __init__(self, cfg: DiTConfig, *, rngs: nnx.Rngs):
    kw = dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype, rngs=rngs)
    self.linear = dense(cfg.model_channels, cfg.patch_out_features, (shd.EMBED, shd.PATCH_OUT), **kw)
    self.adaln_modulation = AdaLNModulation(cfg, 2, rngs=rngs)
    self.eps = cfg.norm_eps

  def __call__(self, x, t_emb, adaln_lora):
    d = x.shape[-1]
    shift, scale = jnp.split((self.adaln_modulation(t_emb) + adaln_lora[..., : 2 * d])[:, :, None], 2, -1)
    return self.linear(_modulate(x, shift, scale, self.eps))


class DiT(nnx.Module):
  """``MinimalV1LVGDiT`` (Video2World) or ``MiniTrainDIT`` (Text2Image), per ``cfg``."""

  def __init__(self, cfg: DiTConfig, *, rngs: nnx.Rngs):
    self.cfg = cfg
    kw = dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype, rngs=rngs)
    self.x_embedder = dense(cfg.patch_in_features, cfg.model_channels, (shd.PATCH_IN, shd.EMBED), **kw)
    self.t_embedder = TimestepEmbedder(cfg, rngs=rngs)
    self.t_embedding_norm = rms_norm(cfg.model_channels, (None,), eps=cfg.norm_eps, **kw)

    @nnx.split_rngs(splits=cfg.num_blocks)
    @nnx.vmap(in_axes=(0,), out_axes=0, transform_metadata={nnx.PARTITION_NAME: shd.LAYERS})
    def make_blocks(rngs):
      return Block(cfg, rngs=rngs)

    self.blocks = make_blocks(rngs)
    self.final_layer = FinalLayer(cfg, rngs=rngs)

  def _check_inputs(self, x, timesteps, text):
    cfg = self.cfg
    b, t, h, w, c = x.shape
    p, pt = cfg.patch_spatial, cfg.patch_temporal
    if c != cfg.in_channels:
      raise ValueError(f"DiT: latent has {c} channels, expected {cfg.in_channels} ([B, T, H, W, C])")
    if h % p or w % p or t % pt:
      raise ValueError(f"DiT: latent (T, H, W) = {(t, h, w)} not divisible by patch ({pt}, {p}, {p})")
    if h // p > cfg.max_img_h // p or w // p > cfg.max_img_w // p or t // pt > cfg.max_frames // pt:
      raise ValueError(
        f"DiT: latent (T, H, W) = {(t, h, w)} exceeds the RoPE range "
        f"({cfg.max_frames}, {cfg.max_img_h}, {cfg.max_img_w})"
      )
    if timesteps.shape != (b, t // pt):
      raise ValueError(f"DiT: timesteps shape {timesteps.shape}, expected [B, T] = {(b, t // pt)}")
    if text.ndim != 3 or text.shape[0] != b or text.shape[2] != cfg.crossattn_emb_channels:
      raise ValueError(
        f"DiT: text embeddings shape {text.shape}, expected [B, X, E] with B={b}, "
        f"E={cfg.crossattn_emb_channels}"
      )

  def embed_inputs(self, x, condition_mask=None, padding_mask=None):
    """Concatenates the mask channels and patch-embeds. Returns [B, T', H', W', D]."""
    cfg = self.cfg
    b, t, h, w, _ = x.shape
    parts = [x.astype(cfg.dtype)]
    if cfg.condition_mask_channel:
      cm = jnp.zeros((b, t), cfg.dtype) if condition_mask is None else condition_mask.astype(cfg.dtype)
      parts.append(jnp.broadcast_to(cm[:, :, None, None, None], (b, t, h, w, 1)))
    if cfg.concat_padding_mask:
      pm = jnp.zeros((b, h, w), cfg.dtype) if padding_mask is None else padding_mask.astype(cfg.dtype)
      parts.append(jnp.broadcast_to(pm[:, None, :, :, None], (b, t, h, w, 1)))
    tokens = patchify(jnp.concatenate(parts, axis=-1), cfg.patch_spatial, cfg.patch_temporal)
    return shd.constrain(self.x_embedder(tokens), (shd.BATCH, shd.TIME, None, None, shd.ACT_EMBED))

  def __call__(
    self,
    x: jax.Array,
    timesteps: jax.Array,
    text: jax.Array,
    condition_mask: jax.Array | None = None,
    padding_mask: jax.Array | None = None,
    feature_indices: Sequence[int] = (),
  ):
    """Runs the network.

    Args:
      x: [B, T, H, W, 16] preconditioned latent (c_in·x_sigma with clean conditioning frames).
      timesteps: [B, T] per-latent-frame c_noise t = sigma / (1 + sigma).
      text: [B, X, E] text embeddings (zero vectors past the prompt; deliberately unmasked).
      condition_mask: [B, T], 1 on conditioning latent frames (Video2World; None = zeros).
      padding_mask: [B, H, W] at latent resolution (None = zeros, as upstream always passes).
      feature_indices: block indices whose outputs to return as well (for the discriminator).

    Returns:
      F [B, T, H, W, 16] in the compute dtype (a velocity); with ``feature_indices`` also a
      list of [B, T', H', W', D] token grids, one per index, in the given order.
    """
    cfg = self.cfg
    self._check_inputs(x, timesteps, text)
    tokens = self.embed_inputs(x, condition_mask, padding_mask)
    b, t, h, w, d = tokens.shape
    rope = rope_angles(
      t, h, w, cfg.head_dim,
      (cfg.rope_t_extrapolation_ratio, cfg.rope_h_extrapolation_ratio, cfg.rope_w_extrapolation_ratio),
    )
    rope = shd.constrain(rope, (shd.LENGTH, None))
    sincos = timestep_sinusoid(timesteps, d, cfg.dtype)
    adaln_lora = self.t_embedder(sincos)  # [B, T, 3D], shared by every modulation
    t_emb = self.t_embedding_norm(sincos)  # the blocks see the normed sinusoid, not the MLP
    text = text.astype(cfg.dtype)

    hidden, feats = self._run_blocks(
      tokens.reshape(b, t, h * w, d), t_emb, adaln_lora, text, rope, tuple(feature_indices)
    )
    out = self.final_layer(hidden, t_emb, adaln_lora).reshape(b, t, h, w, -1)
    out = unpatchify(out, cfg.patch_spatial, cfg.patch_temporal, cfg.out_channels)
    if feature_indices:
      return out, [f.reshape(b, t, h, w, d) for f in feats]
    return out

  def _run_blocks(self, x, t_emb, adaln_lora, text, rope, feature_indices):
    cfg = self.cfg
    for i in feature_indices:
      if not 0 <= i < cfg.num_blocks:
        raise ValueError(f"DiT: feature index {i} outside [0, {cfg.num_blocks})")
    graphdef, stacked = nnx.split(self.blocks)

    def body(x, layer_state):
      return nnx.merge(graphdef, layer_state)(x, t_emb, adaln_lora, text, rope), None

    policy = remat_policy(cfg.remat_policy)
    if policy is not None:
      body = jax.checkpoint(body, policy=policy, prevent_cse=not cfg.scan_blocks)

    # Split the stack at each requested feature index so features come out of a scan boundary
    # rather than from a per-layer select over a feature buffer.
    bounds = sorted(set(i + 1 for i in feature_indices) | {cfg.num_blocks})
    feats, start = {}, 0
    for stop in bounds:
      segment = jax.tree.map(lambda a: a[start:stop], stacked)
      if cfg.scan_blocks:
        x, _ = jax.lax.scan(body, x, segment)
      else:
        for i in range(stop - start):
          x, _ = body(x, jax.tree.map(lambda a: a[i], segment))
      feats[stop - 1] = x
      start = stop
    return x, [feats[i] for i in feature_indices]


def apply(graphdef, params, *args, **kwargs):
  """Pure forward pass over a parameter pytree: ``nnx.merge(graphdef, params)(*args)``."""
  return nnx.merge(graphdef, params)(*args, **kwargs)


def init_abstract(cfg: DiTConfig):
  """(graphdef, abstract params) without allocating: shapes, dtypes and logical axis names."""
  return nnx.split(nnx.eval_shape(lambda: DiT(cfg, rngs=nnx.Rngs(0))))


def param_count(params) -> int:
  """Total number of parameters of a params tree (arrays or ShapeDtypeStructs)."""
  return sum(math.prod(x.shape) for x in jax.tree.leaves(params))
