"""Golden checks of one causal conv and one residual block against a float64 NumPy reference.

The reference is written from upstream's formulas in upstream's layout ([B, C, T, H, W] and
PyTorch weights [O, I, kT, kH, kW]), with the weights taken from ``to_torch_state_dict``, so the
layout conversion and the names are checked along with the maths:

* ``CausalConv3d(i, o, k, padding=p)``: pad time by ``2 p_t`` zeros in front only (fewer when a
  cache of past frames is concatenated), space by ``p`` on both sides, then a valid conv;
* ``RMS_norm``: ``x / max(||x||_C, 1e-12) * sqrt(C) * gamma``;
* ``ResidualBlock``: ``shortcut(x) + conv(SiLU(RMS(conv(SiLU(RMS(x))))))``.
"""

import jax
import numpy as np
from flax import nnx

from d4m_jax.tokenizer import upstream_names

# float32 vs float64 on O(1) values with sums of <= 27 * 8 terms: float32 rounding is ~1e-6;
# 2e-5 leaves margin but catches any wrong tap, transpose or padding (errors are O(0.1)).
ATOL = 2e-5


def ref_causal_conv3d(x, w, b, cache=None):
  """Upstream ``CausalConv3d.forward`` in float64: x [B, I, T, H, W], w [O, I, kT, kH, kW]."""
  _, _, kt, kh, kw = w.shape
  front = kt - 1  # 2 * padding_t with padding_t = (kT - 1) / 2 in every VAE use
  if cache is not None and front > 0:
    x = np.concatenate([cache, x], axis=2)
    front -= cache.shape[2]
  x = np.pad(x, ((0, 0), (0, 0), (front, 0), ((kh - 1) // 2,) * 2, ((kw - 1) // 2,) * 2))
  t, h, wd = x.shape[2] - kt + 1, x.shape[3] - kh + 1, x.shape[4] - kw + 1
  y = np.zeros((x.shape[0], w.shape[0], t, h, wd))
  for dt in range(kt):
    for dh in range(kh):
      for dw in range(kw):
        patch = x[:, :, dt : dt + t, dh : dh + h, dw : dw + wd]
        y += np.einsum("oi,bithw->bothw", w[:, :, dt, dh, dw], patch)
  return y + b[None, :, None, None, None]


def ref_rms_norm(x, gamma):
  norm = np.sqrt(np.sum(x * x, axis=1, keepdims=True))
  return x / np.maximum(norm, 1e-12) * np.sqrt(x.shape[1]) * gamma.reshape(1, -1, 1, 1, 1)


def ref_silu(x):
  return x / (1.0 + np.exp(-x))


def ref_residual_block(x, sd, prefix):
  h = x
  if f"{prefix}.shortcut.weight" in sd:
    h = ref_causal_conv3d(x, sd[f"{prefix}.shortcut.weight"], sd[f"{prefix}.shortcut.bias"])
  r = ref_silu(ref_rms_norm(x, sd[f"{prefix}.residual.0.gamma"]))
  r = ref_causal_conv3d(r, sd[f"{prefix}.residual.2.weight"], sd[f"{prefix}.residual.2.bias"])
  r = ref_silu(ref_rms_norm(r, sd[f"{prefix}.residual.3.gamma"]))
  r = ref_causal_conv3d(r, sd[f"{prefix}.residual.6.weight"], sd[f"{prefix}.residual.6.bias"])
  return r + h


def _to_ncthw(x):
  return np.asarray(x, np.float64).transpose(0, 4, 1, 2, 3)


def _state_dict(small_vae, small_cfg):
  _, params = small_vae
  sd = upstream_names.to_torch_state_dict(params, small_cfg)
  return {k: v.astype(np.float64) for k, v in sd.items()}


def test_causal_conv_matches_reference_whole_and_cached(small_vae, small_cfg):
  graphdef, params = small_vae
  conv = nnx.merge(graphdef, params).encoder.conv1  # CausalConv3d(3, 4, 3, padding=1)
  sd = _state_dict(small_vae, small_cfg)
  w, b = sd["encoder.conv1.weight"], sd["encoder.conv1.bias"]
  x = np.random.default_rng(0).uniform(-1, 1, (2, 5, 8, 8, 3)).astype(np.float32)
  want = ref_causal_conv3d(_to_ncthw(x), w, b)
  y, _ = jax.jit(lambda v: conv(v))(x)
  np.testing.assert_allclose(_to_ncthw(y), want, atol=ATOL, rtol=0)
  # Upstream's chunked form: frame 0 alone, then frames 1-4 with frame 0 as the cache (one
  # zero frame of padding left). It equals the whole-clip conv, and so does ours.
  chunked = np.concatenate(
    [ref_causal_conv3d(_to_ncthw(x[:, :1]), w, b),
     ref_causal_conv3d(_to_ncthw(x[:, 1:]), w, b, cache=_to_ncthw(x[:, :1]))], axis=2)
  np.testing.assert_allclose(chunked, want, atol=1e-12)
  y0, cache = conv(x[:, :1])
  y1, _ = conv(x[:, 1:], cache)
  np.testing.assert_allclose(_to_ncthw(np.concatenate([y0, y1], 1)), want, atol=ATOL, rtol=0)


def test_residual_block_with_shortcut_matches_reference(small_vae, small_cfg):
  graphdef, params = small_vae
  # Encoder level 1's first block widens 4 -> 8 channels, so it has the 1x1x1 shortcut.
  block = nnx.merge(graphdef, params).encoder.downsamples[2]
  sd = _state_dict(small_vae, small_cfg)
  assert "encoder.downsamples.2.shortcut.weight" in sd
  x = np.random.default_rng(1).standard_normal((2, 5, 4, 4, 4)).astype(np.float32)
  want = ref_residual_block(_to_ncthw(x), sd, "encoder.downsamples.2")
  y, _ = jax.jit(lambda v: block(v))(x)
  assert y.shape == (2, 5, 4, 4, 8)
  np.testing.assert_allclose(_to_ncthw(y), want, atol=ATOL, rtol=0)


def test_identity_shortcut_block_matches_reference(small_vae, small_cfg):
  graphdef, params = small_vae
  block = nnx.merge(graphdef, params).decoder.middle[0]  # ResidualBlock(16, 16)
  sd = _state_dict(small_vae, small_cfg)
  x = np.random.default_rng(2).standard_normal((1, 3, 2, 2, 16)).astype(np.float32)
  want = ref_residual_block(_to_ncthw(x), sd, "decoder.middle.0")
  y, _ = jax.jit(lambda v: block(v))(x)
  np.testing.assert_allclose(_to_ncthw(y), want, atol=ATOL, rtol=0)


def test_cpu_conv3d_as_2d_equals_the_3d_convolution():
  """The CPU lowering (time taps folded into channels, `layers._conv3d_as_2d`) is the same conv
  as `lax.conv_general_dilated` in 3D (the GPU path) for the strides and paddings the VAE uses."""
  import jax.numpy as jnp
  from d4m_jax.tokenizer import layers

  cases = [((3, 3, 3), (1, 1, 1), ((0, 0), (1, 1), (1, 1))),  # causal 3x3x3 (cache concatenated)
           ((3, 1, 1), (2, 1, 1), ((0, 0), (0, 0), (0, 0))),  # downsample3d's time conv
           ((1, 1, 1), (1, 1, 1), ((0, 0), (0, 0), (0, 0))),  # 1x1x1 shortcut
           ((3, 3, 3), (1, 2, 2), ((2, 0), (1, 1), (0, 1)))]  # time padding, spatial stride
  rng = np.random.default_rng(0)
  for k, strides, pad in cases:
    x = jnp.asarray(rng.normal(size=(2, 7, 8, 8, 4)), jnp.float32)
    w = jnp.asarray(rng.normal(size=k + (4, 5)), jnp.float32)
    ours = layers._conv3d_as_2d(x, w, strides, pad)
    ref = jax.lax.conv_general_dilated(x, w, strides, pad,
                                       dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))
    assert ours.shape == ref.shape, (k, strides, ours.shape, ref.shape)
    np.testing.assert_allclose(np.asarray(ours), np.asarray(ref), atol=ATOL * 10, rtol=1e-5,
                               err_msg=f"kernel {k} strides {strides} padding {pad}")
