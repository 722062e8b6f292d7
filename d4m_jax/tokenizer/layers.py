"""Building blocks of the causal video VAE: causal 3D conv, RMS norm, resampling, blocks.

Every temporal operation is causal and carries an explicit feature cache, so the same code runs
a whole clip at once or a clip in consecutive chunks (upstream's ``feat_cache`` inference):

* ``CausalConv3d`` with temporal kernel ``k`` pads ``k - 1`` frames on the past side only. Its
  cache is the last ``k - 1`` input frames; a missing cache means zeros, which is exactly the
  zero padding of a whole-clip pass, so ``conv(concat(a, b)) == concat(conv(a), conv(b, cache))``.
* ``Resample("downsample3d")`` passes the clip's first frame through untouched and applies a
  stride-2 temporal conv (no padding) from there on; its cache is the last frame seen.
* ``Resample("upsample3d")`` doubles every frame but the first with a causal temporal conv
  that starts from zeros at frame 1 (upstream's ``"Rep"`` marker).

Layers take ``first`` (static): True when the input starts at the clip's first frame. Activations
are channels-last ``[B, T, H, W, C]``; kernels are ``[kT, kH, kW, C_in, C_out]`` (Conv3d),
``[kH, kW, C_in, C_out]`` (Conv2d) or ``[C_in, C_out]`` (1x1 convs of the attention block).
Parameters are initialised like PyTorch's ``Conv`` defaults (uniform with bound 1/sqrt(fan_in)),
with the attention output projection at zero as upstream.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import jax
import jax.numpy as jnp
from flax import nnx

Cache = Any  # a pytree of arrays (or None) mirroring the layer structure


def torch_uniform_init(fan_in: int):
  """PyTorch's default Conv/Linear init, ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))``."""
  bound = 1.0 / math.sqrt(fan_in)

  def init(key, shape, dtype=jnp.float32):
    return jax.random.uniform(key, shape, dtype, -bound, bound)

  return init


def _conv(x, kernel, bias, strides: Sequence[int], padding, dtype):
  """N-d conv (1 batch dim, channels last) with the kernel's spatial rank, in ``dtype``."""
  nd = kernel.ndim - 2
  x, kernel = x.astype(dtype), kernel.astype(dtype)
  if nd == 3 and jax.default_backend() == "cpu":
    y = _conv3d_as_2d(x, kernel, tuple(strides), padding)
  else:
    spec = {3: ("NDHWC", "DHWIO", "NDHWC"), 2: ("NHWC", "HWIO", "NHWC")}[nd]
    y = jax.lax.conv_general_dilated(x, kernel, tuple(strides), padding, dimension_numbers=spec)
  return y + bias.astype(dtype)


def _conv3d_as_2d(x, kernel, strides: tuple[int, int, int], padding):
  """A 3D conv as one 2D conv over frames whose channels hold the ``k_t`` time taps.

  XLA:CPU lowers 3D convolutions to a generic loop that ran 4-15x slower (forward + backward)
  than its 2D convolutions on this VAE's shapes ([1, 11, 64, 64, 8], [1, 7, 32, 32, 16], 2-core
  CPU), so on the CPU the ``k_t`` shifted frame stacks are concatenated on the channel axis
  (``k_t``x the input's memory) and convolved with the kernel reshaped to
  ``[kH, kW, k_t * C_in, C_out]``: the same sum of products. GPUs keep cuDNN's 3D convolution.

  Args:
    x: [B, T, H, W, C_in]. kernel: [kT, kH, kW, C_in, C_out].
    strides: (time, height, width). padding: ((t0, t1), (h0, h1), (w0, w1)).

  Returns:
    [B, T_out, H_out, W_out, C_out].
  """
  (t0, t1), hpad, wpad = padding
  if t0 or t1:
    x = jnp.pad(x, ((0, 0), (t0, t1), (0, 0), (0, 0), (0, 0)))
  b, t, h, w, c = x.shape
  kt, kh, kw, _, c_out = kernel.shape
  st = strides[0]
  t_out = (t - kt) // st + 1
  if t_out < 1:
    raise ValueError(f"conv3d: {t} frames (after padding) are fewer than the kernel's {kt}")
  taps = [x[:, i : i + st * (t_out - 1) + 1 : st] for i in range(kt)]  # each [B, T_out, H, W, C]
  stacked = jnp.concatenate(taps, axis=-1).reshape(b * t_out, h, w, kt * c)
  k2 = jnp.transpose(kernel, (1, 2, 0, 3, 4)).reshape(kh, kw, kt * c, c_out)
  y = jax.lax.conv_general_dilated(stacked, k2, strides[1:], (hpad, wpad),
                                   dimension_numbers=("NHWC", "HWIO", "NHWC"))
  return y.reshape((b, t_out) + y.shape[1:])


class CausalConv3d(nnx.Module):
  """Conv3d with causal time padding (``k_t - 1`` past frames) and symmetric spatial padding.

  Upstream ``CausalConv3d(i, o, k, padding=p)`` pads time by ``2 p_t`` at the front; every use
  in the VAE has ``p_t = (k_t - 1) / 2``, i.e. ``k_t - 1`` past frames, and ``p = (k - 1) / 2``
  spatially. ``causal=False`` gives the unpadded strided time conv of ``downsample3d``.
  """

  def __init__(
    self, in_ch: int, out_ch: int, kernel_size: Sequence[int] | int = 3, *, time_stride: int = 1,
    causal: bool = True, dtype: str, param_dtype: str, rngs: nnx.Rngs,
  ):
    k = (kernel_size,) * 3 if isinstance(kernel_size, int) else tuple(kernel_size)
    fan_in = in_ch * math.prod(k)
    init = torch_uniform_init(fan_in)
    self.kernel = nnx.Param(init(rngs.params(), k + (in_ch, out_ch), jnp.dtype(param_dtype)))
    self.bias = nnx.Param(init(rngs.params(), (out_ch,), jnp.dtype(param_dtype)))
    self.time_stride = time_stride
    self.context = k[0] - 1 if causal else 0  # past frames kept in the cache
    self.spatial_pad = ((k[1] - 1) // 2, (k[2] - 1) // 2)
    self.dtype = jnp.dtype(dtype)

  def zero_cache(self, x: jax.Array) -> jax.Array | None:
    """The cache before the first frame (zeros) for inputs shaped like ``x``."""
    if self.context == 0:
      return None
    b, _, h, w, c = x.shape
    return jnp.zeros((b, self.context, h, w, c), self.dtype)

  def __call__(self, x: jax.Array, cache: jax.Array | None = None) -> tuple[jax.Array, Cache]:
    """Args: x [B, T, H, W, C_in]; cache [B, k_t - 1, H, W, C_in] (None: zeros).

    Returns:
      ``(y, new_cache)``: y [B, T', H, W, C_out] (T' = T, or the strided count), and the last
      ``k_t - 1`` frames of ``concat(cache, x)`` (None for temporal kernel 1 / non-causal).
    """
    ph, pw = self.spatial_pad
    if self.context:
      cache = self.zero_cache(x) if cache is None else cache
      x = jnp.concatenate([cache.astype(self.dtype), x.astype(self.dtype)], axis=1)
      new_cache = x[:, -self.context :]
    else:
      new_cache = None
    pad = ((0, 0), (ph, ph), (pw, pw))
    y = _conv(x, self.kernel[...], self.bias[...], (self.time_stride, 1, 1), pad, self.dtype)
    return y, new_cache


class Conv2d(nnx.Module):
  """Per-frame 3x3 conv; ``stride=2`` pads one row/column at the bottom/right (``ZeroPad2d``)."""

  def __init__(self, in_ch: int, out_ch: int, *, stride: int, dtype, param_dtype, rngs):
    init = torch_uniform_init(in_ch * 9)
    self.kernel = nnx.Param(init(rngs.params(), (3, 3, in_ch, out_ch), jnp.dtype(param_dtype)))
    self.bias = nnx.Param(init(rngs.params(), (out_ch,), jnp.dtype(param_dtype)))
    self.stride = stride
    self.dtype = jnp.dtype(dtype)

  def __call__(self, x: jax.Array) -> jax.Array:
    """[B, T, H, W, C_in] -> [B, T, H / stride, W / stride, C_out]."""
    b, t, h, w, c = x.shape
    pad = ((0, 1), (0, 1)) if self.stride == 2 else ((1, 1), (1, 1))
    y = _conv(x.reshape(b * t, h, w, c), self.kernel[...], self.bias[...], (self.stride,) * 2, pad,
              self.dtype)
    return y.reshape((b, t) + y.shape[1:])


class RMSNorm(nnx.Module):
  """Upstream ``RMS_norm``: ``F.normalize(x, dim=C) * sqrt(C) * gamma`` (no bias, no mean)."""

  def __init__(self, dim: int, *, eps: float, param_dtype, rngs: nnx.Rngs):
    del rngs
    self.gamma = nnx.Param(jnp.ones((dim,), jnp.dtype(param_dtype)))
    self.eps = eps
    self.scale = math.sqrt(dim)

  def __call__(self, x: jax.Array) -> jax.Array:
    xf = x.astype(jnp.float32)
    # x / max(||x||, eps), as F.normalize; statistics in float32 even for bf16 compute.
    inv = jax.lax.rsqrt(jnp.maximum(jnp.sum(xf * xf, axis=-1, keepdims=True), self.eps**2))
    return (xf * inv * self.scale * self.gamma[...].astype(jnp.float32)).astype(x.dtype)


class ResidualBlock(nnx.Module):
  """``RMS -> SiLU -> CausalConv3d -> RMS -> SiLU -> CausalConv3d`` plus a 1x1x1 shortcut."""

  def __init__(self, in_ch: int, out_ch: int, *, eps: float, dtype, param_dtype, rngs):
    kw = dict(dtype=dtype, param_dtype=param_dtype, rngs=rngs)
    self.norm1 = RMSNorm(in_ch, eps=eps, param_dtype=param_dtype, rngs=rngs)
    self.conv1 = CausalConv3d(in_ch, out_ch, 3, **kw)
    self.norm2 = RMSNorm(out_ch, eps=eps, param_dtype=param_dtype, rngs=rngs)
    self.conv2 = CausalConv3d(out_ch, out_ch, 3, **kw)
    self.shortcut = CausalConv3d(in_ch, out_ch, 1, **kw) if in_ch != out_ch else None

  def __call__(self, x, cache: Cache = None, first: bool = True) -> tuple[jax.Array, Cache]:
    """[B, T, H, W, C_in] -> [B, T, H, W, C_out]; cache ``{"conv1", "conv2"}``."""
    del first
    cache = cache or {}
    h = x if self.shortcut is None else self.shortcut(x)[0]
    y, c1 = self.conv1(jax.nn.silu(self.norm1(x)), cache.get("conv1"))
    y, c2 = self.conv2(jax.nn.silu(self.norm2(y)), cache.get("conv2"))  # dropout 0 upstream
    return y + h.astype(y.dtype), {"conv1": c1, "conv2": c2}


class AttentionBlock(nnx.Module):
  """Single-head self-attention over each frame's H*W positions (no mixing across time)."""

  def __init__(self, dim: int, *, eps: float, dtype, param_dtype, rngs):
    init = torch_uniform_init(dim)
    pd = jnp.dtype(param_dtype)
    self.norm = RMSNorm(dim, eps=eps, param_dtype=param_dtype, rngs=rngs)
    self.to_qkv_kernel = nnx.Param(init(rngs.params(), (dim, 3 * dim), pd))
    self.to_qkv_bias = nnx.Param(init(rngs.params(), (3 * dim,), pd))
    self.proj_kernel = nnx.Param(jnp.zeros((dim, dim), pd))  # zero-initialised upstream
    self.proj_bias = nnx.Param(init(rngs.params(), (dim,), pd))
    self.dtype = jnp.dtype(dtype)

  def __call__(self, x, cache: Cache = None, first: bool = True) -> tuple[jax.Array, Cache]:
    """[B, T, H, W, C] -> same; stateless in time, so the cache is None."""
    del cache, first
    b, t, h, w, c = x.shape
    y = self.norm(x).astype(self.dtype)
    qkv = y @ self.to_qkv_kernel[...].astype(self.dtype) + self.to_qkv_bias[...].astype(self.dtype)
    # Upstream splits the 3C channels as [q | k | v] and attends over one frame's H*W tokens.
    q, k, v = (a.reshape(b * t, h * w, 1, c) for a in jnp.split(qkv, 3, axis=-1))
    o = jax.nn.dot_product_attention(q, k, v).reshape(b, t, h, w, c)
    o = o @ self.proj_kernel[...].astype(self.dtype) + self.proj_bias[...].astype(self.dtype)
    return x + o.astype(x.dtype), None


class Resample(nnx.Module):
  """2x spatial (and optionally temporal) down- or upsampling, upstream ``Resample``.

  Modes: ``downsample2d`` (pad bottom/right, 3x3 stride-2 conv per frame), ``downsample3d``
  (that, then a stride-2 temporal conv after the first frame), ``upsample2d`` (nearest 2x, 3x3
  conv to C / 2), ``upsample3d`` (a causal temporal conv to 2C that splits every frame after the
  first into two, then the 2D upsampling).
  """

  MODES = ("downsample2d", "downsample3d", "upsample2d", "upsample3d")

  def __init__(self, dim: int, mode: str, *, dtype, param_dtype, rngs):
    if mode not in self.MODES:
      raise ValueError(f"Resample: mode {mode!r} not in {self.MODES}")
    kw = dict(dtype=dtype, param_dtype=param_dtype, rngs=rngs)
    self.mode = mode
    if mode.startswith("up"):
      self.conv = Conv2d(dim, dim // 2, stride=1, **kw)
    else:
      self.conv = Conv2d(dim, dim, stride=2, **kw)
    if mode == "upsample3d":
      self.time_conv = CausalConv3d(dim, 2 * dim, (3, 1, 1), **kw)
    elif mode == "downsample3d":
      self.time_conv = CausalConv3d(dim, dim, (3, 1, 1), time_stride=2, causal=False, **kw)
    else:
      self.time_conv = None

  def __call__(self, x, cache: Cache = None, first: bool = True) -> tuple[jax.Array, Cache]:
    """Args: x [B, T, H, W, C]; cache from the previous chunk; first: x starts at frame 0.

    Returns:
      ``(y, cache)``. Frame counts: down3d ``1 + 2m -> 1 + m`` (first) / ``2m -> m``; up3d
      ``1 + n -> 1 + 2n`` (first) / ``n -> 2n``; 2d modes keep T.
    """
    if self.mode == "upsample3d":
      x, cache = self._time_upsample(x, cache, first)
    if self.mode.startswith("up"):
      x = jnp.repeat(jnp.repeat(x, 2, axis=2), 2, axis=3)  # nearest-exact at scale 2
    x = self.conv(x)
    if self.mode == "downsample3d":
      x, cache = self._time_downsample(x, cache, first)
    return x, cache

  def _time_downsample(self, x, cache, first):
    if first:
      # Frame 0 is kept as is; windows [0, 1, 2], [2, 3, 4], ... give the rest.
      y = x[:, :1] if x.shape[1] < 3 else jnp.concatenate([x[:, :1], self.time_conv(x)[0]], 1)
    else:
      if cache is None:
        raise ValueError("Resample(downsample3d): a chunk after the first needs the cache")
      y = self.time_conv(jnp.concatenate([cache.astype(x.dtype), x], axis=1))[0]
    return y.astype(x.dtype), x[:, -1:]

  def _time_upsample(self, x, cache, first):
    b, _, h, w, c = x.shape
    head, rest = (x[:, :1], x[:, 1:]) if first else (None, x)
    if rest.shape[1] == 0:  # only frame 0: the temporal conv has not started yet
      return x, self.time_conv.zero_cache(x) if cache is None else cache
    y, cache = self.time_conv(rest, cache)  # [B, n, H, W, 2C]
    n = rest.shape[1]
    # Channel s * C + c of frame i becomes channel c of frame 2 i + s (upstream reshape/stack).
    y = y.reshape(b, n, h, w, 2, c).transpose(0, 1, 4, 2, 3, 5).reshape(b, 2 * n, h, w, c)
    y = y.astype(x.dtype)
    return (y if head is None else jnp.concatenate([head, y], axis=1)), cache
