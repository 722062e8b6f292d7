"""The ResNet-18-shaped image encoders of the action model and DETR's 2D sine positions.

ACT encodes each camera with an ImageNet ResNet-18 (``training_stack.md`` 2.1). Here the trunk is
trained from scratch (no weights can be fetched at run time), so FrozenBatchNorm becomes
GroupNorm: batch statistics of a random net mean nothing, and GroupNorm does not couple the
samples of a data-parallel shard. The shape is ResNet-18's: a 7x7 stride-2 stem conv and a 3x3
stride-2 max-pool, then ``len(vision_channels)`` stages of ``vision_blocks`` BasicBlocks, the
first block of every stage after the first with stride 2. The final map is average-pooled to
``side x side`` cells (ACT keeps the full map; ours keeps the sequence short enough for 9 history
frames x 2 cameras + 93 imagined keyframes), projected to the model width, and paired with DETR's
2D sine position embedding of the pooled grid.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from d4m_jax import sharding as shd

# ImageNet statistics, as ACT normalises its camera frames (in [0, 1] units).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_GN_EPS = 1e-5  # torch's GroupNorm default


def sine_position_2d(height: int, width: int, dim: int, temperature: float = 10000.0) -> jax.Array:
  """DETR's normalised 2D sine position embedding of an ``height x width`` grid.

  Row and column positions 1..H (1..W) are divided by the last one (+1e-6) and scaled to 2 pi;
  each axis gets ``dim // 2`` channels of interleaved (sin, cos) pairs whose frequencies
  follow ``temperature ** (2 (j // 2) / (dim // 2))``; the y channels come first.

  Args:
    height, width: grid size.
    dim: output width D (even).

  Returns:
    [height * width, dim] float32, row-major over the grid.
  """
  if dim % 4:
    raise ValueError(f"sine_position_2d: dim must be a multiple of 4, got {dim}")
  half = dim // 2
  eps, scale = 1e-6, 2 * math.pi
  ys = jnp.arange(1, height + 1, dtype=jnp.float32) / (height + eps) * scale
  xs = jnp.arange(1, width + 1, dtype=jnp.float32) / (width + eps) * scale
  freq = temperature ** (2 * (jnp.arange(half) // 2) / half)  # [half]

  def embed(pos):  # [n] -> [n, half]: channel 2i is sin, 2i + 1 cos, of the same frequency
    angles = pos[:, None] / freq
    return jnp.where(jnp.arange(half) % 2 == 0, jnp.sin(angles), jnp.cos(angles))

  ey = jnp.broadcast_to(embed(ys)[:, None, :], (height, width, half))
  ex = jnp.broadcast_to(embed(xs)[None, :, :], (height, width, half))
  return jnp.concatenate([ey, ex], axis=-1).reshape(height * width, dim)


def _conv(cin: int, cout: int, k: int, stride: int, *, dtype, rngs: nnx.Rngs) -> nnx.Conv:
  # torchvision's ResNet init (kaiming normal, fan_out, ReLU gain); no bias before a norm.
  # The output channels carry EMBED so large kernels shard over fsdp with the rest.
  init = jax.nn.initializers.variance_scaling(2.0, "fan_out", "normal")
  pad = (k - 1) // 2
  return nnx.Conv(
    cin, cout, (k, k), strides=(stride, stride), padding=((pad, pad), (pad, pad)), use_bias=False,
    dtype=dtype, param_dtype=jnp.float32,
    kernel_init=nnx.with_partitioning(init, (None, None, None, shd.EMBED), eager_sharding=False),
    rngs=rngs,
  )


def _norm(c: int, groups: int, *, dtype, rngs: nnx.Rngs) -> nnx.GroupNorm:
  if c % groups:
    raise ValueError(f"vision encoder: {c} channels are not divisible by vision_groups {groups}")
  return nnx.GroupNorm(c, num_groups=groups, epsilon=_GN_EPS, dtype=dtype, param_dtype=jnp.float32,
                       rngs=rngs)


class BasicBlock(nnx.Module):
  """ResNet BasicBlock: two 3x3 convs with GroupNorm; a 1x1 conv shortcut when the shape changes."""

  def __init__(self, cin: int, cout: int, stride: int, groups: int, *, dtype, rngs: nnx.Rngs):
    kw = dict(dtype=dtype, rngs=rngs)
    self.conv1 = _conv(cin, cout, 3, stride, **kw)
    self.norm1 = _norm(cout, groups, **kw)
    self.conv2 = _conv(cout, cout, 3, 1, **kw)
    self.norm2 = _norm(cout, groups, **kw)
    if stride != 1 or cin != cout:
      self.down_conv = _conv(cin, cout, 1, stride, **kw)
      self.down_norm = _norm(cout, groups, **kw)
    else:
      self.down_conv = self.down_norm = None

  def __call__(self, x: jax.Array) -> jax.Array:
    """[B, H, W, Cin] -> [B, H / stride, W / stride, Cout]."""
    h = jax.nn.relu(self.norm1(self.conv1(x)))
    h = self.norm2(self.conv2(h))
    skip = x if self.down_conv is None else self.down_norm(self.down_conv(x))
    return jax.nn.relu(h + skip)


class VisionEncoder(nnx.Module):
  """uint8 frames -> ``side^2`` tokens of width ``dim_model`` each, plus their sine positions.

  Args (constructor):
    channels: per-stage output channels (the stem has ``channels[0]``).
    blocks: BasicBlocks per stage.
    groups: GroupNorm groups.
    image_size: input side (checked at call time).
    tokens_side: pooled grid side (0: the full final map).
    dim_model: token width D.
    dtype: activation dtype; parameters are float32.
  """

  def __init__(self, channels, blocks: int, groups: int, image_size: int, tokens_side: int,
               dim_model: int, *, dtype, rngs: nnx.Rngs):
    kw = dict(dtype=dtype, rngs=rngs)
    self.stem_conv = _conv(3, channels[0], 7, 2, **kw)
    self.stem_norm = _norm(channels[0], groups, **kw)
    stages, cin = [], channels[0]
    for i, cout in enumerate(channels):
      for j in range(blocks):
        stride = 2 if i > 0 and j == 0 else 1
        stages.append(BasicBlock(cin, cout, stride, groups, **kw))
        cin = cout
    self.blocks = nnx.List(stages)
    # ACT's 1x1 input_proj conv is a per-cell linear map, so it commutes with the average pool;
    # pooling first makes it cheaper.
    init = jax.nn.initializers.variance_scaling(2.0, "fan_out", "normal")
    self.proj = nnx.Linear(cin, dim_model, dtype=dtype, param_dtype=jnp.float32, rngs=rngs,
                           kernel_init=nnx.with_partitioning(init, (None, shd.EMBED),
                                                             eager_sharding=False))
    self.image_size = image_size
    self.map_side = image_size // (4 * 2 ** (len(channels) - 1))
    self.side = tokens_side or self.map_side
    self.dim_model = dim_model
    self.dtype = dtype

  @property
  def num_tokens(self) -> int:
    """Tokens per frame, ``side^2``."""
    return self.side * self.side

  def positions(self) -> jax.Array:
    """[side^2, D] float32 DETR sine positions of the pooled grid."""
    return sine_position_2d(self.side, self.side, self.dim_model)

  def __call__(self, frames: jax.Array) -> jax.Array:
    """Encodes frames.

    Args:
      frames: [..., H, W, 3] uint8 (H = W = image_size); leading axes are flattened, B outermost.

    Returns:
      [..., side^2, D] tokens in the activation dtype.
    """
    lead = frames.shape[:-3]
    x = frames.reshape((-1,) + frames.shape[-3:])
    x = (x.astype(jnp.float32) / 255.0 - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)
    x = shd.constrain(x.astype(self.dtype), (shd.BATCH, shd.HEIGHT, shd.WIDTH, shd.CHANNELS))
    x = jax.nn.relu(self.stem_norm(self.stem_conv(x)))
    x = nnx.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
    for block in self.blocks:
      x = shd.constrain(block(x), (shd.BATCH, shd.HEIGHT, shd.WIDTH, shd.CHANNELS))
    n, h, w, c = x.shape
    s = self.side
    x = x.reshape(n, s, h // s, s, w // s, c).astype(jnp.float32).mean(axis=(2, 4))
    tokens = self.proj(x.astype(self.dtype).reshape(n, s * s, c))
    return tokens.reshape(lead + (s * s, self.dim_model))
