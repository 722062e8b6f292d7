"""Reconstruction metrics: PSNR and SSIM (Gaussian window), in jax.numpy so they jit.

SSIM follows Wang et al. (2004) as dm-pix / TensorFlow compute it: an 11 x 11 Gaussian window
with sigma 1.5 applied separably with "valid" filtering (no padding), K1 = 0.01, K2 = 0.03,
constants ``(K * data_range)^2``, the SSIM map averaged over positions and channels per image.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def psnr(a: jax.Array, b: jax.Array, data_range: float = 255.0) -> jax.Array:
  """Peak signal-to-noise ratio per image, ``10 log10(range^2 / MSE)``.

  Args:
    a, b: [..., H, W, C] images of the same shape (any real dtype).
    data_range: max - min of the pixel scale (255 for uint8, 2 for [-1, 1]).

  Returns:
    [...] float32 dB (inf where the images are identical).
  """
  if a.shape != b.shape:
    raise ValueError(f"psnr: shapes differ, {a.shape} vs {b.shape}")
  mse = jnp.mean(jnp.square(a.astype(jnp.float32) - b.astype(jnp.float32)), axis=(-3, -2, -1))
  return 10.0 * jnp.log10(data_range**2 / mse)


def gaussian_window(size: int = 11, sigma: float = 1.5) -> jax.Array:
  """The normalised 1-D Gaussian taps [size] (the 2-D window is their outer product)."""
  x = jnp.arange(size, dtype=jnp.float32) - (size - 1) / 2.0
  w = jnp.exp(-0.5 * jnp.square(x / sigma))
  return w / jnp.sum(w)


def _filter(x: jax.Array, taps: jax.Array) -> jax.Array:
  """Valid separable filtering of [N, H, W, C] along H then W, per channel."""
  n, h, w, c = x.shape
  k = taps.shape[0]
  y = jnp.moveaxis(x, -1, 1).reshape(n * c, 1, h, w)
  y = jax.lax.conv_general_dilated(y, taps.reshape(1, 1, k, 1), (1, 1), "VALID",
                                   precision=jax.lax.Precision.HIGHEST)
  y = jax.lax.conv_general_dilated(y, taps.reshape(1, 1, 1, k), (1, 1), "VALID",
                                   precision=jax.lax.Precision.HIGHEST)
  return jnp.moveaxis(y.reshape(n, c, h - k + 1, w - k + 1), 1, -1)


def ssim(
  a: jax.Array,
  b: jax.Array,
  data_range: float = 255.0,
  *,
  window: int = 11,
  sigma: float = 1.5,
  k1: float = 0.01,
  k2: float = 0.03,
) -> jax.Array:
  """Structural similarity per image.

  Args:
    a, b: [..., H, W, C] images of the same shape, H and W >= ``window``.
    data_range: max - min of the pixel scale.
    window, sigma: Gaussian window size and width.
    k1, k2: stability constants, ``C_i = (k_i * data_range)^2``.

  Returns:
    [...] float32 mean SSIM (1 for identical images).
  """
  if a.shape != b.shape:
    raise ValueError(f"ssim: shapes differ, {a.shape} vs {b.shape}")
  if a.ndim < 3 or a.shape[-3] < window or a.shape[-2] < window:
    raise ValueError(f"ssim: images [..., H, W, C] need H, W >= {window}, got shape {a.shape}")
  lead = a.shape[:-3]
  x = a.astype(jnp.float32).reshape((-1,) + a.shape[-3:])
  y = b.astype(jnp.float32).reshape((-1,) + b.shape[-3:])
  taps = gaussian_window(window, sigma)
  # Local (co)variances as E[xy] - E[x]E[y] under the window, on data centred by one offset
  # per image: the moments are unchanged, but in float32 E[x^2] - E[x]^2 at 8-bit scale
  # (~1e4) would otherwise cancel to ~1e-3 absolute error against C2 = 58.5.
  offset = 0.5 * (jnp.mean(x, axis=(1, 2, 3), keepdims=True)
                  + jnp.mean(y, axis=(1, 2, 3), keepdims=True))
  xc, yc = x - offset, y - offset
  mu_xc, mu_yc = _filter(xc, taps), _filter(yc, taps)
  mu_x, mu_y = mu_xc + offset, mu_yc + offset
  var_x = _filter(xc * xc, taps) - mu_xc**2
  var_y = _filter(yc * yc, taps) - mu_yc**2
  cov = _filter(xc * yc, taps) - mu_xc * mu_yc
  c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
  s = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2))
  return jnp.mean(s, axis=(-3, -2, -1)).reshape(lead)
