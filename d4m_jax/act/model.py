"""``ActionModel``: the in-context conditioned ACT (tokens -> encoder -> queries -> action chunk).

The encoder sequence is, in order (``act/__init__.py`` has the input contract):

  [z] [proprio] [text x 1 or max_text_tokens] [real frames: S slots x N cameras x side^2]
  [imagined keyframes: K x side_i^2]   (the last group only when ``use_imagination``)

As in ACT / DETR the positional information is not added to the tokens once but to the queries
and keys of every attention layer: learned 1D embeddings for z, proprio and text; DETR 2D sine
positions of each frame's pooled grid plus learned embeddings of the frame slot s, the camera n,
and (for the imagined video) the keyframe index k. ``chunk_size`` learned queries (zero targets)
cross-attend to the encoder output; a Linear head gives the chunk.

The CVAE of ACT: at training (``"actions"`` in the batch) a BERT-like encoder over
[CLS, proprio, a_1..a_C] with a fixed sinusoidal position table and a key-padding mask from
``is_pad`` gives (mu, logvar) and z = mu + exp(logvar / 2) eps; without actions z = 0.

Departures from ACT: dropout acts on the sublayer outputs and the feed-forward hidden layer but
not on the attention probabilities (``jax.nn.dot_product_attention`` has no dropout, and the
cuDNN path is the reason to use it); with ``text_tokens="all"`` padded text rows are masked as
keys in the encoder and in the decoder's cross-attention.

Usage (pure, jittable)::

  graphdef, params = init_model(cfg, jax.random.key(0))
  out = apply(graphdef, params, batch, rng=key, train=True)   # out.actions [B, C, A] float32
"""

from __future__ import annotations

from typing import Mapping

import flax.struct
import jax
import jax.numpy as jnp
from flax import nnx

from d4m_jax import sharding as shd
from d4m_jax.act.config import ActConfig
from d4m_jax.act.vision import VisionEncoder
from d4m_jax.layers import attention as attn_lib
from d4m_jax.models.dit import param_count as count_params  # noqa: F401  (re-exported)

_LN_EPS = 1e-5  # torch's LayerNorm default, as ACT uses


@flax.struct.dataclass
class ActOutput:
  """Model outputs.

  Attributes:
    actions: [B, C, A] float32 predicted (normalised) chunk.
    mu, logvar: [B, latent_dim] float32 CVAE posterior, or None (no VAE or no actions given).
  """

  actions: jax.Array
  mu: jax.Array | None = None
  logvar: jax.Array | None = None


def _linear(din: int, dout: int, axes, *, dtype, rngs: nnx.Rngs) -> nnx.Linear:
  # ACT re-initialises every transformer matrix with xavier_uniform; biases start at zero.
  part = lambda init, a: nnx.with_partitioning(init, a, eager_sharding=False)
  return nnx.Linear(din, dout, dtype=dtype, param_dtype=jnp.float32, rngs=rngs,
                    kernel_init=part(jax.nn.initializers.xavier_uniform(), tuple(axes)),
                    bias_init=part(jax.nn.initializers.zeros, (None,)))


def _table(n: int, d: int, rngs: nnx.Rngs) -> nnx.Param:
  # Learned embeddings (torch nn.Embedding init: N(0, 1)).
  init = nnx.with_partitioning(jax.nn.initializers.normal(1.0), (None, shd.EMBED),
                               eager_sharding=False)
  return nnx.Param(init(rngs.params(), (n, d), jnp.float32))


def _layer_norm(d: int, *, dtype, rngs: nnx.Rngs) -> nnx.LayerNorm:
  return nnx.LayerNorm(d, epsilon=_LN_EPS, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)


def sinusoid_table(n: int, d: int) -> jax.Array:
  """ACT's fixed 1D table: angle p / 10000^(2 (j // 2) / d), sin on even j, cos on odd j.

  Returns:
    [n, d] float32.
  """
  j = jnp.arange(d)
  angles = jnp.arange(n, dtype=jnp.float32)[:, None] / 10000.0 ** (2 * (j // 2) / d)
  return jnp.where(j % 2 == 0, jnp.sin(angles), jnp.cos(angles))


def dropout(x: jax.Array, rate: float, key: jax.Array | None) -> jax.Array:
  """Inverted dropout; the identity when ``key`` is None (inference) or ``rate`` is 0."""
  if key is None or rate == 0.0:
    return x
  keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)
  return jnp.where(keep, x / (1.0 - rate), jnp.zeros([], x.dtype)).astype(x.dtype)


def _sub(key, i):
  return None if key is None else jax.random.fold_in(key, i)


class MultiHeadAttention(nnx.Module):
  """``nn.MultiheadAttention``: q/k/v/out projections with biases, scale 1/sqrt(K)."""

  def __init__(self, cfg: ActConfig, *, rngs: nnx.Rngs):
    d, kw = cfg.dim_model, dict(dtype=jnp.dtype(cfg.dtype), rngs=rngs)
    self.q_proj = _linear(d, d, (shd.EMBED, shd.HEADS), **kw)
    self.k_proj = _linear(d, d, (shd.EMBED, shd.HEADS), **kw)
    self.v_proj = _linear(d, d, (shd.EMBED, shd.HEADS), **kw)
    self.out_proj = _linear(d, d, (shd.HEADS, shd.EMBED), **kw)
    self.num_heads = cfg.num_heads
    self.impl = cfg.attention_impl

  def __call__(self, q, k, v, mask=None):
    """Args: q [B, Sq, D]; k, v [B, Skv, D]; mask [B, Skv] bool (True: attend) or None.

    Returns: [B, Sq, D].
    """
    b, sq, d = q.shape
    heads = lambda x: x.reshape(x.shape[0], x.shape[1], self.num_heads, d // self.num_heads)
    q, k, v = heads(self.q_proj(q)), heads(self.k_proj(k)), heads(self.v_proj(v))
    if mask is None:
      # The DiT's kernel switch (cuDNN flash on GPU for bf16), run on local shapes under a mesh.
      # The sequence is never context-split here, so the "cross-attention" exchange-free path
      # is exact for self-attention too.
      out = attn_lib.attention(q, k, v, impl=self.impl, cp_mode="allgather", self_attention=False)
    else:
      # Key-padding masks take the XLA path: short sequences, and GSPMD partitions it over B.
      out = jax.nn.dot_product_attention(q, k, v, mask=mask[:, None, None, :])
    return self.out_proj(out.reshape(b, sq, d))


class FeedForward(nnx.Module):
  """Linear(D, F) -> activation -> dropout -> Linear(F, D)."""

  def __init__(self, cfg: ActConfig, *, rngs: nnx.Rngs):
    kw = dict(dtype=jnp.dtype(cfg.dtype), rngs=rngs)
    self.linear1 = _linear(cfg.dim_model, cfg.dim_feedforward, (shd.EMBED, shd.MLP), **kw)
    self.linear2 = _linear(cfg.dim_feedforward, cfg.dim_model, (shd.MLP, shd.EMBED), **kw)
    self.act = jax.nn.relu if cfg.activation == "relu" else jax.nn.gelu
    self.rate = cfg.dropout

  def __call__(self, x, key):
    h = shd.constrain(self.act(self.linear1(x)), (shd.BATCH, None, shd.ACT_MLP))
    return self.linear2(dropout(h, self.rate, key))


class EncoderLayer(nnx.Module):
  """DETR encoder layer: self-attention with positions on q and k, then the feed-forward."""

  def __init__(self, cfg: ActConfig, *, rngs: nnx.Rngs):
    kw = dict(dtype=jnp.dtype(cfg.dtype), rngs=rngs)
    self.self_attn = MultiHeadAttention(cfg, rngs=rngs)
    self.ff = FeedForward(cfg, rngs=rngs)
    self.norm1 = _layer_norm(cfg.dim_model, **kw)
    self.norm2 = _layer_norm(cfg.dim_model, **kw)
    self.pre_norm, self.rate = cfg.pre_norm, cfg.dropout

  def __call__(self, x, pos, mask, key):
    """x [B, S, D]; pos [S, D] or [B, S, D]; mask [B, S] or None; key for dropout or None."""
    h = self.norm1(x) if self.pre_norm else x
    qk = h + pos
    x = x + dropout(self.self_attn(qk, qk, h, mask), self.rate, _sub(key, 0))
    if not self.pre_norm:
      x = self.norm1(x)
    h = self.norm2(x) if self.pre_norm else x
    x = x + dropout(self.ff(h, _sub(key, 1)), self.rate, _sub(key, 2))
    x = x if self.pre_norm else self.norm2(x)
    return shd.constrain(x, (shd.BATCH, None, shd.ACT_EMBED))


class DecoderLayer(nnx.Module):
  """DETR decoder layer: query self-attention, cross-attention to the memory, feed-forward."""

  def __init__(self, cfg: ActConfig, *, rngs: nnx.Rngs):
    kw = dict(dtype=jnp.dtype(cfg.dtype), rngs=rngs)
    self.self_attn = MultiHeadAttention(cfg, rngs=rngs)
    self.cross_attn = MultiHeadAttention(cfg, rngs=rngs)
    self.ff = FeedForward(cfg, rngs=rngs)
    self.norm1 = _layer_norm(cfg.dim_model, **kw)
    self.norm2 = _layer_norm(cfg.dim_model, **kw)
    self.norm3 = _layer_norm(cfg.dim_model, **kw)
    self.pre_norm, self.rate = cfg.pre_norm, cfg.dropout

  def __call__(self, x, query_pos, memory, memory_pos, memory_mask, key):
    """x [B, C, D]; query_pos [C, D]; memory [B, S, D]; memory_pos [S, D]; memory_mask [B, S]."""
    pre = self.pre_norm
    h = self.norm1(x) if pre else x
    x = x + dropout(self.self_attn(h + query_pos, h + query_pos, h), self.rate, _sub(key, 0))
    x = x if pre else self.norm1(x)
    h = self.norm2(x) if pre else x
    out = self.cross_attn(h + query_pos, memory + memory_pos, memory, memory_mask)
    x = x + dropout(out, self.rate, _sub(key, 1))
    x = x if pre else self.norm2(x)
    h = self.norm3(x) if pre else x
    x = x + dropout(self.ff(h, _sub(key, 2)), self.rate, _sub(key, 3))
    x = x if pre else self.norm3(x)
    return shd.constrain(x, (shd.BATCH, None, shd.ACT_EMBED))


class Encoder(nnx.Module):
  """A stack of ``EncoderLayer``; a final LayerNorm only with pre-norm (as ACT)."""

  def __init__(self, cfg: ActConfig, num_layers: int, *, rngs: nnx.Rngs):
    self.layers = nnx.List([EncoderLayer(cfg, rngs=rngs) for _ in range(num_layers)])
    self.norm = (_layer_norm(cfg.dim_model, dtype=jnp.dtype(cfg.dtype), rngs=rngs)
                 if cfg.pre_norm else None)

  def __call__(self, x, pos, mask, key):
    for i, layer in enumerate(self.layers):
      x = layer(x, pos, mask, _sub(key, i))
    return x if self.norm is None else self.norm(x)


class Decoder(nnx.Module):
  """A stack of ``DecoderLayer`` and a final LayerNorm (always, as ACT)."""

  def __init__(self, cfg: ActConfig, *, rngs: nnx.Rngs):
    self.layers = nnx.List([DecoderLayer(cfg, rngs=rngs) for _ in range(cfg.num_decoder_layers)])
    self.norm = _layer_norm(cfg.dim_model, dtype=jnp.dtype(cfg.dtype), rngs=rngs)

  def __call__(self, x, query_pos, memory, memory_pos, memory_mask, key):
    for i, layer in enumerate(self.layers):
      x = layer(x, query_pos, memory, memory_pos, memory_mask, _sub(key, i))
    return self.norm(x)


def _check(batch: Mapping[str, jax.Array], key: str, shape: tuple, what: str, dtype=None):
  if key not in batch:
    raise ValueError(f"ActionModel: batch has no {key!r} ({what} {shape}); keys: {sorted(batch)}")
  x = batch[key]
  if x.ndim != len(shape) or any(e is not None and e != s for e, s in zip(shape, x.shape)):
    want = "(" + ", ".join("?" if e is None else str(e) for e in shape) + ")"
    raise ValueError(f"ActionModel: batch[{key!r}] has shape {tuple(x.shape)}, expected {what} "
                     f"{want}")
  if dtype is not None and x.dtype != jnp.dtype(dtype):
    raise ValueError(f"ActionModel: batch[{key!r}] has dtype {x.dtype}, expected "
                     f"{jnp.dtype(dtype)}")


def check_batch(batch: Mapping[str, jax.Array], cfg: ActConfig) -> int:
  """Validates the entries the model reads (``act/__init__.py`` contract); returns B.

  Raises:
    ValueError: a missing entry, or one of the wrong shape or dtype (names key and expectation).
  """
  _check(batch, "proprio", (None, cfg.proprio_dim), "[B, P]")
  b = batch["proprio"].shape[0]
  s, n, hw = cfg.num_frames, len(cfg.cameras), cfg.image_size
  _check(batch, "images", (b, s, n, hw, hw, 3), "[B, S, N, H, W, 3]", jnp.uint8)
  _check(batch, "text", (b, None, cfg.text_dim), "[B, L, Dt]")
  if cfg.use_imagination:
    k, hi = cfg.num_imagined, cfg.imagined_size
    _check(batch, "imagined", (b, k, hi, hi, 3), "[B, K, Hi, Wi, 3]", jnp.uint8)
  if "actions" in batch:
    _check(batch, "actions", (b, cfg.chunk_size, cfg.action_dim), "[B, C, A]")
    if cfg.use_vae:
      _check(batch, "is_pad", (b, cfg.chunk_size), "[B, C]", jnp.bool_)
  return b


class ActionModel(nnx.Module):
  """The in-context conditioned action model; see the module docstring."""

  def __init__(self, cfg: ActConfig, *, rngs: nnx.Rngs):
    self.cfg = cfg
    d, dt = cfg.dim_model, jnp.dtype(cfg.dtype)
    kw = dict(dtype=dt, rngs=rngs)
    vis = dict(channels=cfg.vision_channels, blocks=cfg.vision_blocks, groups=cfg.vision_groups,
               dim_model=d, **kw)
    # One trunk for every real camera (ACT shares its backbone), a second for imagined frames.
    self.vision = VisionEncoder(image_size=cfg.image_size, tokens_side=cfg.history_tokens_side,
                                **vis)
    self.imagined_vision = (
      VisionEncoder(image_size=cfg.imagined_size, tokens_side=cfg.imagined_tokens_side, **vis)
      if cfg.use_imagination else None)
    self.latent_proj = _linear(cfg.latent_dim, d, (None, shd.EMBED), **kw)
    self.proprio_proj = _linear(cfg.proprio_dim, d, (None, shd.EMBED), **kw)
    self.text_proj = _linear(cfg.text_dim, d, (shd.CONTEXT_EMBED, shd.EMBED), **kw)
    self.num_text = 1 if cfg.text_tokens == "pooled" else cfg.max_text_tokens
    self.pos_1d = _table(2 + self.num_text, d, rngs)  # z, proprio, text
    self.frame_embed = _table(cfg.num_frames, d, rngs)
    self.camera_embed = _table(len(cfg.cameras), d, rngs)
    self.keyframe_embed = _table(cfg.num_imagined, d, rngs) if cfg.use_imagination else None
    self.encoder = Encoder(cfg, cfg.num_encoder_layers, rngs=rngs)
    self.decoder = Decoder(cfg, rngs=rngs)
    self.query_embed = _table(cfg.chunk_size, d, rngs)
    self.action_head = _linear(d, cfg.action_dim, (shd.EMBED, None), **kw)
    if cfg.use_vae:
      self.vae_cls = _table(1, d, rngs)
      self.vae_proprio_proj = _linear(cfg.proprio_dim, d, (None, shd.EMBED), **kw)
      self.vae_action_proj = _linear(cfg.action_dim, d, (None, shd.EMBED), **kw)
      self.vae_encoder = Encoder(cfg, cfg.num_vae_layers, rngs=rngs)
      self.vae_out = _linear(d, 2 * cfg.latent_dim, (shd.EMBED, None), **kw)
    else:
      self.vae_cls = self.vae_proprio_proj = self.vae_action_proj = None
      self.vae_encoder = self.vae_out = None

  def _posterior(self, proprio, actions, is_pad, key):
    """(mu, logvar) [B, latent] float32 from [CLS, proprio, a_1..a_C]."""
    b, dt = proprio.shape[0], jnp.dtype(self.cfg.dtype)
    cls = jnp.broadcast_to(self.vae_cls[...].astype(dt)[None], (b, 1, self.cfg.dim_model))
    x = jnp.concatenate([cls, self.vae_proprio_proj(proprio)[:, None],
                         self.vae_action_proj(actions)], axis=1)
    pos = sinusoid_table(x.shape[1], self.cfg.dim_model).astype(dt)
    mask = jnp.concatenate([jnp.ones((b, 2), bool), ~is_pad], axis=1)
    out = self.vae_encoder(shd.constrain(x, (shd.BATCH, None, shd.ACT_EMBED)), pos, mask, key)
    mu, logvar = jnp.split(self.vae_out(out[:, 0]).astype(jnp.float32), 2, axis=-1)
    return mu, logvar

  def _text_tokens(self, text):
    """[B, L, Dt] -> tokens [B, X, D] and their validity mask [B, X] (None when pooled)."""
    text = text.astype(jnp.float32)
    valid = jnp.sum(jnp.square(text), axis=-1) > 0  # zero rows are padding
    if self.cfg.text_tokens == "pooled":
      count = jnp.maximum(jnp.sum(valid, axis=1, keepdims=True), 1)
      pooled = jnp.sum(jnp.where(valid[..., None], text, 0.0), axis=1) / count
      return self.text_proj(pooled.astype(self.cfg.dtype))[:, None], None
    x, length = self.num_text, text.shape[1]
    if length < x:  # pad to a fixed token count; the padding is masked like zero rows
      text = jnp.pad(text, ((0, 0), (0, x - length), (0, 0)))
      valid = jnp.pad(valid, ((0, 0), (0, x - length)))
    return self.text_proj(text[:, :x].astype(self.cfg.dtype)), valid[:, :x]

  def __call__(self, batch: Mapping[str, jax.Array], *, rng: jax.Array | None = None,
               train: bool = False) -> ActOutput:
    """Predicts an action chunk.

    Args:
      batch: the ``act/__init__.py`` contract; ``actions`` (+ ``is_pad``) select the CVAE
        posterior, without them z = 0.
      rng: randomness for dropout (``train``) and the CVAE sample; may be None at inference.
      train: enables dropout.

    Returns:
      ``ActOutput`` with actions [B, C, A] float32 (and mu / logvar with the posterior).

    Raises:
      ValueError: a missing or misshapen batch entry, or no ``rng`` where one is needed.
    """
    cfg = self.cfg
    b = check_batch(batch, cfg)
    dt, d = jnp.dtype(cfg.dtype), cfg.dim_model
    use_posterior = cfg.use_vae and "actions" in batch
    drop = train and cfg.dropout > 0
    if rng is None and (drop or use_posterior):
      raise ValueError("ActionModel: rng is required for dropout (train=True) and for sampling "
                       "the CVAE latent (batch with 'actions')")
    key = _sub(rng, 0) if drop else None
    proprio = batch["proprio"].astype(dt)
    mu = logvar = None
    if use_posterior:
      mu, logvar = self._posterior(proprio, batch["actions"].astype(dt), batch["is_pad"],
                                   _sub(key, 1))
      eps = jax.random.normal(_sub(rng, 1), mu.shape, jnp.float32)
      z = mu + jnp.exp(0.5 * logvar) * eps
    else:
      z = jnp.zeros((b, cfg.latent_dim), jnp.float32)

    text, text_mask = self._text_tokens(batch["text"])
    tokens = [self.latent_proj(z.astype(dt))[:, None], self.proprio_proj(proprio)[:, None], text]
    pos = [self.pos_1d[...]]
    real = self.vision(batch["images"])  # [B, S, N, T, D]
    real_pos = (self.vision.positions()[None, None] + self.frame_embed[...][:, None, None]
                + self.camera_embed[...][None, :, None])
    tokens.append(real.reshape(b, -1, d))
    pos.append(real_pos.reshape(-1, d))
    if cfg.use_imagination:
      imagined = self.imagined_vision(batch["imagined"])  # [B, K, Ti, D]
      tokens.append(imagined.reshape(b, -1, d))
      pos.append((self.imagined_vision.positions()[None]
                  + self.keyframe_embed[...][:, None]).reshape(-1, d))
    x = shd.constrain(jnp.concatenate(tokens, axis=1), (shd.BATCH, None, shd.ACT_EMBED))
    pos = jnp.concatenate(pos, axis=0).astype(dt)
    mask = None
    if text_mask is not None:
      mask = jnp.concatenate([jnp.ones((b, 2), bool), text_mask,
                              jnp.ones((b, x.shape[1] - 2 - self.num_text), bool)], axis=1)
    memory = self.encoder(x, pos, mask, _sub(key, 2))
    queries = jnp.zeros((b, cfg.chunk_size, d), dt)  # DETR's zero targets
    h = self.decoder(queries, self.query_embed[...].astype(dt), memory, pos, mask, _sub(key, 3))
    return ActOutput(actions=self.action_head(h).astype(jnp.float32), mu=mu, logvar=logvar)

  @property
  def num_tokens(self) -> int:
    """Encoder sequence length."""
    cfg = self.cfg
    n = 2 + self.num_text + cfg.num_frames * len(cfg.cameras) * self.vision.num_tokens
    return n + (cfg.num_imagined * self.imagined_vision.num_tokens if cfg.use_imagination else 0)


def apply(graphdef, params, batch: Mapping[str, jax.Array], *, rng: jax.Array | None = None,
          train: bool = False) -> ActOutput:
  """Pure forward pass: ``nnx.merge(graphdef, params)(batch, rng=rng, train=train)``."""
  return nnx.merge(graphdef, params)(batch, rng=rng, train=train)


def predict(graphdef, params, batch: Mapping[str, jax.Array]) -> jax.Array:
  """Inference (z = 0, no dropout): [B, C, A] float32 normalised chunk; targets are ignored.

  ``functools.partial(predict, graphdef, params)`` is the ``act_fn`` of ``act.policy``.
  """
  batch = {k: v for k, v in batch.items() if k not in ("actions", "is_pad")}
  return apply(graphdef, params, batch).actions


def init_model(cfg: ActConfig, rng: jax.Array):
  """(graphdef, params) of a freshly initialised model (params: ``nnx.State`` of fp32 Params).

  The initialisers run as one jitted program: eagerly each of the ~hundred parameters would be
  its own dispatch (tens of seconds on a CPU).
  """
  graphdef, _ = init_abstract(cfg)
  params = jax.jit(lambda k: nnx.state(ActionModel(cfg, rngs=nnx.Rngs(k)), nnx.Param))(rng)
  return graphdef, params


def init_abstract(cfg: ActConfig):
  """(graphdef, abstract params) without allocating: shapes, dtypes and logical axis names."""
  return nnx.split(nnx.eval_shape(lambda: ActionModel(cfg, rngs=nnx.Rngs(0))), nnx.Param)

