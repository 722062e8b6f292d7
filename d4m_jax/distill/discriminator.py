"""The latent discriminator: frozen teacher-DiT features, light trainable 3D-conv heads.

Following the paper ("Latent Adversarial Distillation") and LADD / SF-V / FastGen
(``training_stack.md`` section 1): the feature network is a frozen copy of the adapted DiT
(the teacher weights). A latent ``x`` is diffused to ``x' = x + sigma' eps`` and run through
the teacher exactly as in denoising (``conditioning.denoise``: ``c_in`` scaling, clean
conditioning frames, per-frame ``c_noise``), so the features are the ones the pretrained net was
trained to produce. The outputs of a few configurable blocks ([B, T', H', W', D] token grids)
each feed one head:

  LayerNorm(D) -> Conv3d(D, C, k) -> GroupNorm -> LeakyReLU(0.2)
               -> Conv3d(C, C, k) -> GroupNorm -> LeakyReLU(0.2) -> Conv3d(C, 1, 1)

giving one logit per token-grid position (a latent position at patch resolution), [B, T', H', W'].
3D kernels mix space and time, which SF-V found necessary to judge motion.

Only the heads train: the teacher parameters are a separate input that callers pass through
``jax.lax.stop_gradient`` (done here), so no optimizer ever sees them. Gradients still flow
through the frozen network into its *input*, which is how the generator gets its adversarial
signal.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from d4m_jax import diffusion
from d4m_jax import sharding as shd
from d4m_jax.layers.linear import layer_norm
from d4m_jax.models import dit


@dataclasses.dataclass(frozen=True)
class DiscriminatorConfig:
  """Heads of the latent discriminator.

  Attributes:
    feature_indices: teacher blocks whose outputs feed a head; empty means the default
      ``depth * {1/2, 3/4, 1} - 1`` (FastGen's placement, e.g. 13, 20, 27 of 28 blocks).
    hidden_channels: C, width of each head.
    kernel_size: (t, h, w) of the two 3D convolutions.
    num_groups: GroupNorm groups (must divide ``hidden_channels``).
    negative_slope: of the LeakyReLU.
  """

  feature_indices: tuple[int, ...] = ()
  hidden_channels: int = 128
  kernel_size: tuple[int, int, int] = (3, 3, 3)
  num_groups: int = 8
  negative_slope: float = 0.2

  def __post_init__(self):
    if self.hidden_channels < 1 or self.hidden_channels % self.num_groups:
      raise ValueError(
        f"DiscriminatorConfig: hidden_channels {self.hidden_channels} must be a positive "
        f"multiple of num_groups {self.num_groups}"
      )
    if len(self.kernel_size) != 3 or any(k < 1 for k in self.kernel_size):
      raise ValueError(f"DiscriminatorConfig: kernel_size must be 3 positive ints, got "
                       f"{self.kernel_size}")

  def resolve_indices(self, num_blocks: int) -> tuple[int, ...]:
    """The feature block indices for a teacher of ``num_blocks`` blocks (sorted, unique).

    Raises:
      ValueError: an index outside [0, num_blocks).
    """
    if self.feature_indices:
      idx = tuple(sorted(set(int(i) for i in self.feature_indices)))
    else:
      idx = tuple(sorted({max(0, round(num_blocks * f) - 1) for f in (0.5, 0.75, 1.0)}))
    bad = [i for i in idx if not 0 <= i < num_blocks]
    if bad:
      raise ValueError(f"discriminator feature indices {bad} outside [0, {num_blocks})")
    return idx


class ConvHead(nnx.Module):
  """One head: token-grid features [B, T, H, W, D] -> logits [B, T, H, W] (fp32)."""

  def __init__(self, in_channels: int, cfg: DiscriminatorConfig, *, rngs: nnx.Rngs):
    c, k = cfg.hidden_channels, tuple(cfg.kernel_size)
    self.conv1 = nnx.Conv(in_channels, c, k, padding="SAME", rngs=rngs)
    self.norm1 = nnx.GroupNorm(c, num_groups=cfg.num_groups, rngs=rngs)
    self.conv2 = nnx.Conv(c, c, k, padding="SAME", rngs=rngs)
    self.norm2 = nnx.GroupNorm(c, num_groups=cfg.num_groups, rngs=rngs)
    self.out = nnx.Conv(c, 1, (1, 1, 1), rngs=rngs)
    self.slope = cfg.negative_slope

  def __call__(self, feats: jax.Array) -> jax.Array:
    # The residual stream's scale grows with depth and differs between blocks; normalising
    # over D makes one head design (and learning rate) fit every block.
    h = layer_norm(feats.astype(jnp.float32), 1e-6)
    h = jax.nn.leaky_relu(self.norm1(self.conv1(h)), self.slope)
    h = jax.nn.leaky_relu(self.norm2(self.conv2(h)), self.slope)
    return self.out(h)[..., 0]


class DiscriminatorHeads(nnx.Module):
  """One ``ConvHead`` per feature block, stored as ``block_<i>`` (stable checkpoint names)."""

  def __init__(self, feature_dim: int, indices: Sequence[int], cfg: DiscriminatorConfig, *,
               rngs: nnx.Rngs):
    self.indices = tuple(int(i) for i in indices)
    for i in self.indices:
      setattr(self, f"block_{i}", ConvHead(feature_dim, cfg, rngs=rngs))

  def __call__(self, feats: Sequence[jax.Array]) -> list[jax.Array]:
    """Per-head logits [B, T', H', W'] from features in ``indices`` order."""
    if len(feats) != len(self.indices):
      raise ValueError(f"discriminator heads: got {len(feats)} feature maps for blocks "
                       f"{self.indices}")
    return [getattr(self, f"block_{i}")(f) for i, f in zip(self.indices, feats)]


def make_heads(teacher_cfg, cfg: DiscriminatorConfig, rngs: nnx.Rngs) -> DiscriminatorHeads:
  """Heads sized for a teacher with ``DiTConfig`` ``teacher_cfg``."""
  return DiscriminatorHeads(
    teacher_cfg.model_channels, cfg.resolve_indices(teacher_cfg.num_blocks), cfg, rngs=rngs
  )


def teacher_features(
  teacher_graphdef,
  teacher_params,
  x_noisy: jax.Array,
  sigma: jax.Array,
  text: jax.Array,
  condition: diffusion.VideoCondition | None,
  indices: Sequence[int],
) -> list[jax.Array]:
  """Frozen-teacher block outputs for a noisy latent, preconditioned as in ``denoise``.

  Args:
    teacher_graphdef: the DiT graph definition.
    teacher_params: teacher parameters; wrapped in ``stop_gradient`` here.
    x_noisy: ``x + sigma' eps``, [B, T, H, W, C].
    sigma: sigma' per sample [B].
    text: text embeddings [B, X, E].
    condition: conditioning frames (shown clean, as the teacher saw them in training), or None.
    indices: the block indices to read.

  Returns:
    One [B, T', H', W', D] feature map per index, in the teacher's compute dtype.
  """
  frozen = jax.lax.stop_gradient(teacher_params)
  feats: list[jax.Array] = []

  def net_fn(net_input, timesteps, condition_mask):
    # ``denoise`` builds the exact teacher input; the features are taken on the way.
    out, f = dit.apply(teacher_graphdef, frozen, net_input, timesteps, text, condition_mask,
                       feature_indices=tuple(indices))
    feats.extend(f)
    return out.astype(jnp.float32)

  diffusion.denoise(net_fn, x_noisy, sigma, condition)
  return [shd.constrain(f, (shd.BATCH, shd.TIME, None, None, shd.ACT_EMBED)) for f in feats]


def head_logits(heads_graphdef, heads_params, feats: Sequence[jax.Array]) -> list[jax.Array]:
  """Pure heads forward: features -> per-head logits [B, T', H', W'] float32."""
  return nnx.merge(heads_graphdef, heads_params)(feats)
