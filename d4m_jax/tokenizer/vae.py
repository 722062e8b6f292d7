"""The causal video VAE with the Wan2.1 VAE's architecture and interface, in Flax NNX.

``VideoVAE`` mirrors upstream ``WanVAE_``: ``Encoder3d`` (causal conv, residual levels with
2x resampling, a middle block with single-head attention, RMS-norm head to 2 x 16 channels), a
1x1x1 conv to (mu, log-variance), a 1x1x1 conv on the latent, and ``Decoder3d``. A ``1 + 4k``
frame clip ``[B, 1 + 4k, H, W, 3]`` becomes latents ``[B, 1 + k, H / 8, W / 8, 16]``, and the
first latent frame depends on the first pixel frame only.

Encoding can run on the whole clip or in upstream's chunks (the first frame, then windows of
``window`` frames carrying the causal feature cache; ``lax.scan`` over windows, so memory is
bounded by one window). Every temporal operation is causal with an exact cache, so the two are
the same function; they differ only by float rounding (``tests/d4m_jax/tokenizer``). Decoding
likewise: whole, or the first latent frame then windows of latent frames (upstream: 1).

Use it functionally::

  model = VideoVAE(cfg, rngs=nnx.Rngs(0))
  graphdef, params = nnx.split(model)
  z = encode(graphdef, params, video_uint8)          # [B, 1 + k, H/8, W/8, 16], normalised
  video = decode(graphdef, params, z)                # [B, 1 + 4k, H, W, 3] in ~[-1, 1]
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from d4m_jax import sharding as shd
from d4m_jax.tokenizer.config import TokenizerConfig
from d4m_jax.tokenizer.layers import AttentionBlock, CausalConv3d, RMSNorm, Resample, ResidualBlock

_ACT = (shd.BATCH, shd.TIME, shd.HEIGHT, shd.WIDTH, shd.CHANNELS)  # [B, T, H, W, C]


def _kw(cfg: TokenizerConfig, rngs: nnx.Rngs) -> dict:
  return dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype, rngs=rngs)


def _run(layers, x, cache, first):
  """Runs ``layers`` in order, threading each one's cache; returns (x, [caches])."""
  cache = cache or [None] * len(layers)
  new = []
  for layer, c in zip(layers, cache):
    x, c = layer(x, c, first)
    new.append(c)
  return x, new


class Encoder3d(nnx.Module):
  """Upstream ``Encoder3d``; ``downsamples`` / ``middle`` keep upstream's Sequential indices."""

  def __init__(self, cfg: TokenizerConfig, *, rngs: nnx.Rngs):
    kw, eps = _kw(cfg, rngs), cfg.norm_eps
    dims = cfg.encoder_dims
    self.conv1 = CausalConv3d(3, dims[0], 3, **kw)
    down = []
    for i, (in_ch, out_ch) in enumerate(zip(dims[:-1], dims[1:])):
      for _ in range(cfg.num_res_blocks):
        down.append(ResidualBlock(in_ch, out_ch, eps=eps, **kw))
        in_ch = out_ch
      if i != len(cfg.dim_mult) - 1:
        mode = "downsample3d" if cfg.temporal_downsample[i] else "downsample2d"
        down.append(Resample(out_ch, mode, **kw))
    self.downsamples = nnx.List(down)
    c = dims[-1]
    self.middle = nnx.List([
      ResidualBlock(c, c, eps=eps, **kw), AttentionBlock(c, eps=eps, **kw),
      ResidualBlock(c, c, eps=eps, **kw),
    ])
    self.head_norm = RMSNorm(c, eps=eps, param_dtype=cfg.param_dtype, rngs=rngs)
    self.head_conv = CausalConv3d(c, 2 * cfg.z_dim, 3, **kw)

  def __call__(self, x, cache=None, first: bool = True):
    """[B, T, H, W, 3] in [-1, 1] -> ([B, T', H / 8, W / 8, 2 z], cache)."""
    cache = cache or {}
    x, c_in = self.conv1(x, cache.get("conv1"))
    x, c_down = _run(self.downsamples, x, cache.get("downsamples"), first)
    x = shd.constrain(x, _ACT)
    x, c_mid = _run(self.middle, x, cache.get("middle"), first)
    x, c_head = self.head_conv(jax.nn.silu(self.head_norm(x)), cache.get("head_conv"))
    return x, {"conv1": c_in, "downsamples": c_down, "middle": c_mid, "head_conv": c_head}


class Decoder3d(nnx.Module):
  """Upstream ``Decoder3d``: middle block first, then ``num_res_blocks + 1`` blocks per level."""

  def __init__(self, cfg: TokenizerConfig, *, rngs: nnx.Rngs):
    kw, eps = _kw(cfg, rngs), cfg.norm_eps
    dims = cfg.decoder_dims
    temporal_up = cfg.temporal_downsample[::-1]
    self.conv1 = CausalConv3d(cfg.z_dim, dims[0], 3, **kw)
    c = dims[0]
    self.middle = nnx.List([
      ResidualBlock(c, c, eps=eps, **kw), AttentionBlock(c, eps=eps, **kw),
      ResidualBlock(c, c, eps=eps, **kw),
    ])
    up = []
    for i, (in_ch, out_ch) in enumerate(zip(dims[:-1], dims[1:])):
      if i > 0:  # the previous upsampling halved the width
        in_ch //= 2
      for _ in range(cfg.num_res_blocks + 1):
        up.append(ResidualBlock(in_ch, out_ch, eps=eps, **kw))
        in_ch = out_ch
      if i != len(cfg.dim_mult) - 1:
        up.append(Resample(out_ch, "upsample3d" if temporal_up[i] else "upsample2d", **kw))
    self.upsamples = nnx.List(up)
    self.head_norm = RMSNorm(dims[-1], eps=eps, param_dtype=cfg.param_dtype, rngs=rngs)
    self.head_conv = CausalConv3d(dims[-1], 3, 3, **kw)

  def __call__(self, z, cache=None, first: bool = True):
    """[B, T', h, w, z] -> ([B, T, 8 h, 8 w, 3], cache)."""
    cache = cache or {}
    x, c_in = self.conv1(z, cache.get("conv1"))
    x, c_mid = _run(self.middle, x, cache.get("middle"), first)
    x, c_up = _run(self.upsamples, x, cache.get("upsamples"), first)
    x = shd.constrain(x, _ACT)
    x, c_head = self.head_conv(jax.nn.silu(self.head_norm(x)), cache.get("head_conv"))
    return x, {"conv1": c_in, "middle": c_mid, "upsamples": c_up, "head_conv": c_head}


def _chunked(module, x, window: int, out_per_window: int):
  """Runs a causal ``module(x, cache, first)`` on frame 0, then on windows of ``window`` frames.

  Full windows go through one ``lax.scan`` (one compiled body, activations of one window live at
  a time); a shorter remainder window, if any, runs once at the end (as upstream's extra chunk).
  """
  b, t = x.shape[:2]
  out, cache = module(x[:, :1], None, True)
  parts = [out]
  n = (t - 1) // window
  if n:
    graphdef, state = nnx.split(module)
    xs = x[:, 1 : 1 + n * window].reshape((b, n, window) + x.shape[2:]).swapaxes(0, 1)

    def body(cache, xw):
      y, cache = nnx.merge(graphdef, state)(xw, cache, False)
      return cache, y

    cache, ys = jax.lax.scan(body, cache, xs)  # ys [n, B, out_per_window, ...]
    parts.append(ys.swapaxes(0, 1).reshape((b, n * out_per_window) + ys.shape[3:]))
  if (t - 1) % window:
    parts.append(module(x[:, 1 + n * window :], cache, False)[0])
  return jnp.concatenate(parts, axis=1)


class VideoVAE(nnx.Module):
  """Upstream ``WanVAE_`` plus the per-channel latent normalisation of ``VAE``."""

  def __init__(self, cfg: TokenizerConfig, *, rngs: nnx.Rngs):
    kw = _kw(cfg, rngs)
    self.cfg = cfg
    self.encoder = Encoder3d(cfg, rngs=rngs)
    self.conv1 = CausalConv3d(2 * cfg.z_dim, 2 * cfg.z_dim, 1, **kw)
    # Channels [z, 2z) are the log-variance; see ``TokenizerConfig.init_logvar``.
    bias = self.conv1.bias[...]
    self.conv1.bias[...] = bias.at[cfg.z_dim :].set(jnp.asarray(cfg.init_logvar, bias.dtype))
    self.conv2 = CausalConv3d(cfg.z_dim, cfg.z_dim, 1, **kw)
    self.decoder = Decoder3d(cfg, rngs=rngs)

  def _window(self, window, default):
    return default if window == "config" else window

  def moments(self, video: jax.Array, window: int | str | None = None):
    """Posterior mean and log-variance, un-normalised.

    Args:
      video: [B, 1 + 4k, H, W, 3], uint8 or float in [-1, 1].
      window: None (whole clip), ``"config"`` (``cfg.encode_window``) or a multiple of 4.

    Returns:
      ``(mu, logvar)``, each [B, 1 + k, H / 8, W / 8, z] float32.
    """
    cfg = self.cfg
    x = pixels_to_unit(check_video(video, cfg))
    window = self._window(window, cfg.encode_window)
    if window is None:
      h, _ = self.encoder(x)
    else:
      if window < 1 or window % cfg.temporal_compression:
        raise ValueError(
          f"VideoVAE.encode: window {window} must be a positive multiple of the temporal "
          f"compression {cfg.temporal_compression} (frames of a chunk must map to whole latents)"
        )
      h = _chunked(self.encoder, x, window, window // cfg.temporal_compression)
    mu, logvar = jnp.split(self.conv1(h)[0].astype(jnp.float32), 2, axis=-1)
    return mu, logvar

  def encode(self, video: jax.Array, window: int | str | None = None) -> jax.Array:
    """Normalised posterior mean ``(mu - mean_c) / std_c``, [B, 1 + k, H / 8, W / 8, z] f32."""
    mu, _ = self.moments(video, window)
    return normalize_latent(mu, self.cfg)

  def decode_raw(self, z: jax.Array, window: int | str | None = None) -> jax.Array:
    """Un-normalised latents [B, T', h, w, z] -> video [B, 1 + 4 (T' - 1), 8 h, 8 w, 3] f32."""
    cfg = self.cfg
    check_latent(z, cfg)
    x = self.conv2(z)[0]
    window = self._window(window, cfg.decode_window)
    if window is None:
      out, _ = self.decoder(x)
    else:
      if window < 1:
        raise ValueError(f"VideoVAE.decode: window must be >= 1 latent frames, got {window}")
      out = _chunked(self.decoder, x, window, window * cfg.temporal_compression)
    return out.astype(jnp.float32)

  def decode(self, z: jax.Array, window: int | str | None = None) -> jax.Array:
    """Normalised latents -> video in about [-1, 1] (not clamped; see ``unit_to_uint8``)."""
    return self.decode_raw(denormalize_latent(z, self.cfg), window)

  def __call__(self, video: jax.Array, rng: jax.Array | None = None):
    """Training pass: encode the whole clip, sample (or take mu), decode.

    Args:
      video: [B, 1 + 4k, H, W, 3] uint8 or [-1, 1] float.
      rng: key for the reparameterised sample; None decodes the posterior mean.

    Returns:
      ``(recon [B, 1 + 4k, H, W, 3] f32, mu, logvar)`` with un-normalised moments.
    """
    mu, logvar = self.moments(video)
    z = mu
    if rng is not None:
      # Upstream ``sample`` clamps the log-variance to [-30, 20] before exponentiating.
      std = jnp.exp(0.5 * jnp.clip(logvar, -30.0, 20.0))
      z = mu + std * jax.random.normal(rng, mu.shape, mu.dtype)
    return self.decode_raw(z), mu, logvar


def pixels_to_unit(video: jax.Array) -> jax.Array:
  """uint8 -> ``x / 127.5 - 1`` float32; floating input is taken to be in [-1, 1] already."""
  if video.dtype == jnp.uint8:
    return video.astype(jnp.float32) / 127.5 - 1.0
  if not jnp.issubdtype(video.dtype, jnp.floating):
    raise TypeError(f"video: dtype {video.dtype} is neither uint8 nor floating ([-1, 1])")
  return video


def unit_to_uint8(video: jax.Array) -> jax.Array:
  """[-1, 1] float -> uint8, clamped and rounded (the inverse of ``pixels_to_unit``)."""
  return jnp.round((jnp.clip(video, -1.0, 1.0) + 1.0) * 127.5).astype(jnp.uint8)


def check_video(video: jax.Array, cfg: TokenizerConfig) -> jax.Array:
  """Raises ``ValueError`` unless video is [B, 1 + 4k, H, W, 3] with H, W multiples of 8."""
  s, tc = cfg.spatial_compression, cfg.temporal_compression
  if video.ndim != 5 or video.shape[-1] != 3:
    raise ValueError(f"video: shape {video.shape}, expected [B, T, H, W, 3] (channels last)")
  _, t, h, w, _ = video.shape
  if t < 1 or (t - 1) % tc:
    raise ValueError(
      f"video: {t} frames; expected 1 + {tc} k frames (1, {1 + tc}, {1 + 2 * tc}, ...)"
    )
  if h % s or w % s or h == 0 or w == 0:
    raise ValueError(f"video: (H, W) = {(h, w)} must be positive multiples of {s}")
  return video


def check_latent(z: jax.Array, cfg: TokenizerConfig) -> jax.Array:
  """Raises ``ValueError`` unless z is [B, T', h, w, z_dim]."""
  if z.ndim != 5 or z.shape[-1] != cfg.z_dim or z.shape[1] < 1:
    raise ValueError(f"latent: shape {z.shape}, expected [B, T', h, w, {cfg.z_dim}]")
  return z


def _stats(cfg: TokenizerConfig):
  return jnp.asarray(cfg.latent_mean, jnp.float32), jnp.asarray(cfg.latent_std, jnp.float32)


def normalize_latent(mu: jax.Array, cfg: TokenizerConfig) -> jax.Array:
  """``(mu - mean_c) / std_c`` over the last (channel) axis."""
  mean, std = _stats(cfg)
  return (mu.astype(jnp.float32) - mean) / std


def denormalize_latent(z: jax.Array, cfg: TokenizerConfig) -> jax.Array:
  """``z * std_c + mean_c``, the inverse of ``normalize_latent``."""
  mean, std = _stats(cfg)
  return z.astype(jnp.float32) * std + mean


def encode(graphdef, params, video, window: int | str | None = None) -> jax.Array:
  """Pure ``VideoVAE.encode`` over a parameter pytree (jit it with ``window`` static)."""
  return nnx.merge(graphdef, params).encode(video, window)


def decode(graphdef, params, z, window: int | str | None = None) -> jax.Array:
  """Pure ``VideoVAE.decode`` over a parameter pytree."""
  return nnx.merge(graphdef, params).decode(z, window)


def rbg_key(key: jax.Array) -> jax.Array:
  """An RBG-implementation key derived from any key (one small threefry draw).

  Initialising the VAE draws ~150 parameter tensors. XLA compiles each threefry draw into a
  large unrolled program; on XLA-CPU with ``--xla_cpu_use_fusion_emitters=false`` (needed by
  MJX, set for every test) 146 such draws took 3.5 min to compile, against 8 s with the
  RngBitGenerator op that RBG keys use. Statistical quality is the same for initialisation and
  reparameterisation noise; values are not guaranteed identical across backends.
  """
  if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
    bits = jax.random.bits(key, (4,), jnp.uint32)
  else:  # a raw uint32 key
    bits = jax.random.bits(jax.random.wrap_key_data(key), (4,), jnp.uint32)
  return jax.random.wrap_key_data(bits, impl="rbg")


def init_params(cfg: TokenizerConfig, key: jax.Array):
  """(graphdef, params) of a freshly initialised ``VideoVAE``, built under ``jax.jit``."""
  graphdef, _ = init_abstract(cfg)
  params = jax.jit(lambda k: nnx.split(VideoVAE(cfg, rngs=nnx.Rngs(rbg_key(k))))[1])(key)
  return graphdef, params


def init_abstract(cfg: TokenizerConfig):
  """(graphdef, abstract params) without allocating: shapes and dtypes only."""
  return nnx.split(nnx.eval_shape(lambda: VideoVAE(cfg, rngs=nnx.Rngs(0))))


def param_count(params) -> int:
  """Number of parameters in a params tree (arrays or ShapeDtypeStructs)."""
  return sum(math.prod(x.shape) for x in jax.tree.leaves(params))
