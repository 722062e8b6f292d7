"""Configuration and presets of the causal video VAE (the Wan2.1 VAE and a tiny CPU variant).

``wan2.1`` is ``_video_vae`` of Wan2.1 as used by Cosmos-Predict2 (``cosmos_dit.md`` section 9):
base width 96, 16 latent channels, channel multipliers (1, 2, 4, 4), 2 residual blocks per
encoder level (3 per decoder level), temporal downsampling at the 2nd and 3rd resampling, no
attention outside the middle blocks. That gives 8x spatial and 4x temporal compression: a
``1 + 4k`` frame clip becomes ``1 + k`` latent frames. Latents are normalised per channel with the
Wan2.1 statistics, ``z = (mu - mean_c) / std_c``.

``tiny`` keeps the same structure, compression factors and 16-channel interface with base width
16 and one residual block per encoder level, for training from scratch on a CPU. Its latent
statistics start as the identity (mean 0, std 1); ``experiments.train_tokenizer`` measures them
on the training data and saves the trained tokenizer with them (``d4m_jax.tokenizer.saved``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Mapping

# Per-channel posterior-mean statistics of the released Wan2.1 VAE (``VAE.__init__`` upstream).
WAN21_LATENT_MEAN = (
  -0.7571, -0.7089, -0.9113, 0.1075, -0.1745, 0.9653, -0.1517, 1.5508,
  0.4134, -0.0715, 0.5517, -0.3632, -0.1922, -0.9497, 0.2503, -0.2921,
)
WAN21_LATENT_STD = (
  2.8184, 1.4541, 2.3275, 2.6558, 1.2196, 1.7708, 2.6052, 2.0743,
  3.2687, 2.1526, 2.8652, 1.5579, 1.6382, 1.1253, 2.8251, 1.9160,
)


@dataclasses.dataclass(frozen=True)
class TokenizerConfig:
  """Hyper-parameters of the causal 3D-convolution VAE (upstream ``WanVAE_``).

  Attributes:
    base_dim: width of the first level (upstream ``dim``; 96 for Wan2.1).
    z_dim: latent channels (16); the encoder emits ``2 * z_dim`` (mean and log-variance).
    dim_mult: width multiplier of each level; ``len(dim_mult) - 1`` resamplings of 2x each.
    num_res_blocks: residual blocks per encoder level (the decoder has one more per level).
    temporal_downsample: per resampling, whether it also halves time (upstream
      ``temperal_downsample``); the decoder uses the reverse order.
    latent_mean: per-channel mean subtracted from the posterior mean when encoding.
    latent_std: per-channel std the centred posterior mean is divided by.
    norm_eps: the floor of the L2 norm in the RMS norms (``F.normalize``'s 1e-12).
    encode_window: pixel frames per chunk after the first frame in chunked encoding (upstream
      ``temporal_window``; a multiple of the temporal compression). Used by
      ``encode(..., window="config")``.
    decode_window: latent frames per chunk after the first in chunked decoding (upstream: 1).
    init_logvar: initial bias of the log-variance half of ``conv1`` (from-scratch training
      only; imported weights replace it). At PyTorch's default (~0) the reparameterised sample
      carries unit-variance noise that swamps the O(0.1) posterior means of a fresh encoder,
      so training first spends many steps shrinking it; the small KL weight wants a nearly
      deterministic posterior anyway. -6 gives std 0.05.
    param_dtype: storage dtype of the parameters.
    dtype: compute dtype of the convolutions and attention (norm statistics stay float32).
  """

  base_dim: int = 96
  z_dim: int = 16
  dim_mult: tuple[int, ...] = (1, 2, 4, 4)
  num_res_blocks: int = 2
  temporal_downsample: tuple[bool, ...] = (False, True, True)
  latent_mean: tuple[float, ...] = WAN21_LATENT_MEAN
  latent_std: tuple[float, ...] = WAN21_LATENT_STD
  norm_eps: float = 1e-12
  encode_window: int = 4
  decode_window: int = 1
  init_logvar: float = -6.0
  param_dtype: str = "float32"
  dtype: str = "float32"

  def __post_init__(self):
    # ConfigDict overrides arrive as lists; store tuples so the config stays hashable.
    for name in ("dim_mult", "temporal_downsample", "latent_mean", "latent_std"):
      object.__setattr__(self, name, tuple(getattr(self, name)))
    object.__setattr__(
      self, "temporal_downsample", tuple(bool(t) for t in self.temporal_downsample)
    )
    object.__setattr__(self, "latent_mean", tuple(float(v) for v in self.latent_mean))
    object.__setattr__(self, "latent_std", tuple(float(v) for v in self.latent_std))
    if self.base_dim < 1 or self.z_dim < 1 or self.num_res_blocks < 1:
      raise ValueError(
        f"TokenizerConfig: base_dim, z_dim and num_res_blocks must be >= 1, got "
        f"{self.base_dim}, {self.z_dim}, {self.num_res_blocks}"
      )
    if len(self.dim_mult) < 2 or any(m < 1 for m in self.dim_mult):
      raise ValueError(
        f"TokenizerConfig: dim_mult needs >= 2 positive entries, got {self.dim_mult}"
      )
    if len(self.temporal_downsample) != len(self.dim_mult) - 1:
      raise ValueError(
        f"TokenizerConfig: temporal_downsample has {len(self.temporal_downsample)} entries, "
        f"expected len(dim_mult) - 1 = {len(self.dim_mult) - 1}"
      )
    if any(self.base_dim * m % 2 for m in self.dim_mult[1:]):
      # Each decoder upsampling halves the width before the next level.
      raise ValueError(f"TokenizerConfig: base_dim * dim_mult must be even, got {self.base_dim}")
    for name in ("latent_mean", "latent_std"):
      if len(getattr(self, name)) != self.z_dim:
        raise ValueError(
          f"TokenizerConfig: {name} has {len(getattr(self, name))} entries, expected z_dim = "
          f"{self.z_dim}"
        )
    if any(not s > 0 for s in self.latent_std):
      raise ValueError(f"TokenizerConfig: latent_std must be positive, got {self.latent_std}")
    if self.encode_window < 1 or self.encode_window % self.temporal_compression:
      raise ValueError(
        f"TokenizerConfig: encode_window {self.encode_window} must be a positive multiple of the "
        f"temporal compression {self.temporal_compression}"
      )
    if self.decode_window < 1:
      raise ValueError(f"TokenizerConfig: decode_window must be >= 1, got {self.decode_window}")

  @property
  def spatial_compression(self) -> int:
    """Pixels per latent position along H and W (8 for Wan2.1)."""
    return 2 ** (len(self.dim_mult) - 1)

  @property
  def temporal_compression(self) -> int:
    """Pixel frames per latent frame after the first (4 for Wan2.1)."""
    return 2 ** sum(self.temporal_downsample)

  @property
  def encoder_dims(self) -> tuple[int, ...]:
    """Widths ``[dim] + [dim * m for m in dim_mult]`` (upstream ``Encoder3d.dims``)."""
    return tuple(self.base_dim * m for m in (1,) + self.dim_mult)

  @property
  def decoder_dims(self) -> tuple[int, ...]:
    """Widths ``[dim * dim_mult[-1]] + [dim * m for m in reversed(dim_mult)]``."""
    return tuple(self.base_dim * m for m in (self.dim_mult[-1],) + self.dim_mult[::-1])

  def latent_frames(self, num_frames: int) -> int:
    """``1 + (T - 1) // 4`` latent frames for a ``T``-frame clip (``get_latent_num_frames``)."""
    return 1 + (num_frames - 1) // self.temporal_compression

  def pixel_frames(self, num_latent_frames: int) -> int:
    """``1 + 4 (T' - 1)`` pixel frames decoded from ``T'`` latent frames."""
    return 1 + (num_latent_frames - 1) * self.temporal_compression

  def replace(self, **changes: Any) -> "TokenizerConfig":
    return dataclasses.replace(self, **changes)


def wan21_config(**overrides: Any) -> TokenizerConfig:
  """The released Wan2.1 VAE (``_video_vae(dim=96, z_dim=16, ...)``); compute in ``dtype``."""
  return TokenizerConfig().replace(**overrides)


def tiny_config(**overrides: Any) -> TokenizerConfig:
  """Wan2.1's structure at base width 16 with 1 residual block per encoder level (CPU)."""
  base = TokenizerConfig(
    base_dim=16,
    num_res_blocks=1,
    latent_mean=(0.0,) * 16,
    latent_std=(1.0,) * 16,
  )
  return base.replace(**overrides)


PRESETS: Mapping[str, Callable[..., TokenizerConfig]] = {
  "wan2.1": wan21_config,
  "tiny": tiny_config,
}


def get_preset(name: str, **overrides: Any) -> TokenizerConfig:
  """The named preset with dataclass-field ``overrides`` applied.

  Raises:
    KeyError: unknown preset (the message lists the known ones).
  """
  if name not in PRESETS:
    raise KeyError(f"unknown tokenizer preset {name!r}; known presets: {sorted(PRESETS)}")
  return PRESETS[name](**overrides)


def upstream_param_count(cfg: TokenizerConfig) -> int:
  """Parameter count derived from the upstream module structure (no model is built).

  Conv3d ``k x k x k`` has ``k^3 i o + o`` parameters, the RMS norms ``C`` (gamma only, no bias),
  the 1x1 attention convs ``i o + o``. Used to cross-check the built model's count.
  """

  def conv(i, o, k=(3, 3, 3)):
    return math.prod(k) * i * o + o

  def res(i, o):
    return i + conv(i, o) + o + conv(o, o) + (conv(i, o, (1, 1, 1)) if i != o else 0)

  def attn(c):
    return c + (3 * c * c + 3 * c) + (c * c + c)

  z2 = 2 * cfg.z_dim
  enc, dec = cfg.encoder_dims, cfg.decoder_dims
  n = conv(3, enc[0])
  for i, (a, b) in enumerate(zip(enc[:-1], enc[1:])):
    for _ in range(cfg.num_res_blocks):
      n += res(a, b)
      a = b
    if i != len(cfg.dim_mult) - 1:
      n += conv(b, b, (1, 3, 3))  # spatial stride-2 conv
      if cfg.temporal_downsample[i]:
        n += conv(b, b, (3, 1, 1))
  n += 2 * res(enc[-1], enc[-1]) + attn(enc[-1]) + enc[-1] + conv(enc[-1], z2)
  n += conv(z2, z2, (1, 1, 1)) + conv(cfg.z_dim, cfg.z_dim, (1, 1, 1))
  n += conv(cfg.z_dim, dec[0]) + 2 * res(dec[0], dec[0]) + attn(dec[0])
  temporal_up = cfg.temporal_downsample[::-1]
  for i, (a, b) in enumerate(zip(dec[:-1], dec[1:])):
    a = a // 2 if i > 0 else a
    for _ in range(cfg.num_res_blocks + 1):
      n += res(a, b)
      a = b
    if i != len(cfg.dim_mult) - 1:
      n += conv(b, b // 2, (1, 3, 3))
      if temporal_up[i]:
        n += conv(b, 2 * b, (3, 1, 1))
  n += dec[-1] + conv(dec[-1], 3)
  return n
