"""Video2World frame conditioning, ``denoise``, text dropout and guidance.

Conditioning follows Cosmos-Predict2's ``frame_replace`` strategy
(shared/specs/cosmos_dit.md section 8): the first ``n`` latent frames of a clip
are given clean, the network sees them unnoised at ``sigma_conditional = 1e-4``,
and its output on them is overwritten with the ground truth. The network is
never imported here; it is any ``NetFn``:

  F = net_fn(net_input [B, T, H, W, C], timesteps [B, T], condition_mask [B, T])

with text embeddings etc. closed over by the caller.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp

from d4m_jax.diffusion import preconditioning as precond

# (net_input [B, T, H, W, C], timesteps [B, T], condition_mask [B, T]) -> F [B, T, H, W, C].
NetFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
# (x_sigma [B, T, H, W, C], sigma [B]) -> x0 estimate [B, T, H, W, C].
X0Fn = Callable[[jax.Array, jax.Array], jax.Array]

# Noise level the network is told for clean conditioning frames (upstream
# ``sigma_conditional``); c_noise = 1e-4 / (1 + 1e-4).
SIGMA_CONDITIONAL = 1e-4
# Per-sample probability of zeroing the whole text embedding in training.
TEXT_DROPOUT_RATE = 0.2


@flax.struct.dataclass
class VideoCondition:
  """Clean conditioning frames of a batch of latent clips (a pytree).

  Attributes:
    gt_latent: clean latent of the whole clip [B, T, H, W, C] float32; only
      frames where ``mask`` is 1 are read.
    mask: [B, T] float32, 1 on conditioning latent frames (a prefix per sample).
    num_frames: [B] int32, the number of conditioning frames per sample.
  """

  gt_latent: jax.Array
  mask: jax.Array
  num_frames: jax.Array

  def latent_mask(self) -> jax.Array:
    """The mask broadcast to latent rank, [B, T, 1, 1, 1], in the latent dtype."""
    return self.mask[:, :, None, None, None].astype(self.gt_latent.dtype)


def make_condition(gt_latent: jax.Array, num_frames: jax.Array | int) -> VideoCondition:
  """Conditions on the first ``num_frames`` latent frames of ``gt_latent``.

  Args:
    gt_latent: clean latent clip [B, T, H, W, C].
    num_frames: int or [B] int array of conditioning latent frames per sample
      (0 means unconditioned, e.g. images or text-to-video).

  Returns:
    A ``VideoCondition``.

  Raises:
    ValueError: bad latent rank or a ``num_frames`` shape other than [] / [B].
  """
  precond.check_latent(gt_latent, "gt_latent")
  b, t = gt_latent.shape[:2]
  n = jnp.asarray(num_frames, jnp.int32)
  if n.ndim == 0:
    n = jnp.full((b,), n, jnp.int32)
  if n.shape != (b,):
    raise ValueError(f"num_frames must be a scalar or shape [B] = ({b},), got {tuple(n.shape)}")
  mask = (jnp.arange(t)[None, :] < n[:, None]).astype(jnp.float32)  # [B, T]
  return VideoCondition(gt_latent=gt_latent, mask=mask, num_frames=n)


def draw_condition(
  rng: jax.Array, gt_latent: jax.Array, *, min_frames: int = 1, max_frames: int = 2
) -> VideoCondition:
  """Training draw: ``n ~ U{min_frames, ..., max_frames}`` conditioning frames per sample.

  Image batches (T = 1) get 0 frames, as upstream.

  Args:
    rng: PRNG key.
    gt_latent: clean latent clip [B, T, H, W, C].
    min_frames: smallest number of conditioning latent frames (upstream 1).
    max_frames: largest number (upstream 2); must be < T so a frame is left to denoise.

  Returns:
    A ``VideoCondition``.

  Raises:
    ValueError: ``min_frames > max_frames``, negative counts, or ``max_frames >= T``.
  """
  precond.check_latent(gt_latent, "gt_latent")
  b, t = gt_latent.shape[:2]
  if t == 1:
    return make_condition(gt_latent, 0)
  if not 0 <= min_frames <= max_frames:
    raise ValueError(f"need 0 <= min_frames <= max_frames, got {min_frames}, {max_frames}")
  if max_frames >= t:
    raise ValueError(
      f"max_frames={max_frames} must be < T={t} latent frames, otherwise some samples "
      "have no frame left to denoise"
    )
  n = jax.random.randint(rng, (b,), min_frames, max_frames + 1, dtype=jnp.int32)
  return make_condition(gt_latent, n)


def pin_condition(x: jax.Array, condition: VideoCondition | None) -> jax.Array:
  """Sets the conditioning frames of a sampler state to the clean ground truth.

  ``denoise`` never reads the state on conditioning frames (the net sees the
  ground truth there and its output is replaced), so pinning changes no other
  frame; it only keeps the returned states and trajectory clean on those frames.
  """
  if condition is None:
    return x
  m = condition.latent_mask().astype(x.dtype)
  return m * condition.gt_latent.astype(x.dtype) + (1.0 - m) * x


class DenoiseOutput(NamedTuple):
  """Result of ``denoise``; all [B, T, H, W, C] in the dtype of ``x_sigma``."""

  x0: jax.Array  # x0 estimate, ground truth on conditioning frames.
  net_out: jax.Array  # raw network output F (a velocity eps - x0).
  eps: jax.Array  # (x_sigma - x0) / sigma.


def denoise(
  net_fn: NetFn,
  x_sigma: jax.Array,
  sigma: jax.Array,
  condition: VideoCondition | None = None,
  *,
  sigma_conditional: float = SIGMA_CONDITIONAL,
) -> DenoiseOutput:
  """One preconditioned network evaluation (upstream ``Video2WorldPipeline.denoise``).

  net input = mask * gt + (1 - mask) * c_in * x_sigma; per-frame c_noise is
  t(sigma_conditional) on conditioning frames and t(sigma) elsewhere; the x0
  estimate is mask * gt + (1 - mask) * (c_skip x_sigma + c_out F).

  Args:
    net_fn: the network, see ``NetFn``.
    x_sigma: noisy latent [B, T, H, W, C] float32.
    sigma: noise level per sample [B] float32.
    condition: conditioning frames, or None for none (T2I / unconditioned).
    sigma_conditional: the noise level reported for conditioning frames.

  Returns:
    ``DenoiseOutput(x0, net_out, eps)``.

  Raises:
    ValueError: on shape mismatches between ``x_sigma``, ``sigma``, ``condition``
      or the network output.
  """
  precond.check_latent(x_sigma, "x_sigma")
  b, t = x_sigma.shape[:2]
  precond.check_sigma(sigma, b)
  dtype = x_sigma.dtype
  sigma = sigma.astype(dtype)
  pre = precond.rf_preconditioning(precond.expand_sigma(sigma))
  c_noise = jnp.broadcast_to(precond.sigma_to_t(sigma)[:, None], (b, t))  # [B, T]
  net_input = pre.c_in * x_sigma
  if condition is None:
    mask_bt = jnp.zeros((b, t), jnp.float32)
  else:
    if condition.gt_latent.shape != x_sigma.shape or condition.mask.shape != (b, t):
      raise ValueError(
        f"condition (gt_latent {tuple(condition.gt_latent.shape)}, mask "
        f"{tuple(condition.mask.shape)}) does not match x_sigma {tuple(x_sigma.shape)}"
      )
    mask_bt = condition.mask.astype(jnp.float32)
    m = condition.latent_mask().astype(dtype)
    gt = condition.gt_latent.astype(dtype)
    net_input = m * gt + (1.0 - m) * net_input
    t_cond = jnp.asarray(sigma_conditional / (1.0 + sigma_conditional), dtype)
    c_noise = mask_bt.astype(dtype) * t_cond + (1.0 - mask_bt.astype(dtype)) * c_noise
  net_out = net_fn(net_input, c_noise, mask_bt)
  if net_out.shape != x_sigma.shape:
    raise ValueError(
      f"net_fn returned shape {tuple(net_out.shape)}, expected {tuple(x_sigma.shape)}"
    )
  net_out = net_out.astype(dtype)
  x0 = pre.c_skip * x_sigma + pre.c_out * net_out
  if condition is not None:
    x0 = m * gt + (1.0 - m) * x0
  eps = precond.eps_from_x0(x_sigma, x0, sigma)
  return DenoiseOutput(x0=x0, net_out=net_out, eps=eps)


def make_x0_fn(
  net_fn: NetFn,
  condition: VideoCondition | None = None,
  *,
  sigma_conditional: float = SIGMA_CONDITIONAL,
) -> X0Fn:
  """Wraps ``denoise`` into the ``(x_sigma, sigma) -> x0`` function the samplers take."""

  def x0_fn(x_sigma: jax.Array, sigma: jax.Array) -> jax.Array:
    return denoise(net_fn, x_sigma, sigma, condition, sigma_conditional=sigma_conditional).x0

  return x0_fn


def guided_x0_fn(x0_cond_fn: X0Fn, x0_uncond_fn: X0Fn | None, guidance: float) -> X0Fn:
  """Classifier-free guidance in x0 space: ``x0_c + g * (x0_c - x0_u)``.

  The standard-form scale is ``g + 1``; Cosmos defaults are g = 7 (V2W), 4 (T2I).

  Args:
    x0_cond_fn: x0 function with the prompt (and the conditioning frames).
    x0_uncond_fn: x0 function with the negative prompt and the same frames;
      may be None only when ``guidance == 0``.
    guidance: static Python float g. At 0 the unconditional pass is skipped.

  Returns:
    The guided x0 function.

  Raises:
    ValueError: non-zero guidance without an unconditional function.
  """
  guidance = float(guidance)
  if guidance == 0.0:
    return x0_cond_fn
  if x0_uncond_fn is None:
    raise ValueError(f"guidance={guidance} needs an unconditional x0 function, got None")

  def x0_fn(x_sigma: jax.Array, sigma: jax.Array) -> jax.Array:
    x0_c = x0_cond_fn(x_sigma, sigma)
    x0_u = x0_uncond_fn(x_sigma, sigma)
    return x0_c + guidance * (x0_c - x0_u)

  return x0_fn


def text_keep_mask(rng: jax.Array, batch_size: int, rate: float = TEXT_DROPOUT_RATE) -> jax.Array:
  """Per-sample Bernoulli(1 - rate) keep flags [B] float32 for text dropout."""
  if not 0.0 <= rate <= 1.0:
    raise ValueError(f"text dropout rate must be in [0, 1], got {rate}")
  return jax.random.bernoulli(rng, 1.0 - rate, (batch_size,)).astype(jnp.float32)


def drop_text_embeddings(
  rng: jax.Array, embeddings: jax.Array, rate: float = TEXT_DROPOUT_RATE
) -> jax.Array:
  """Training text dropout: zero each sample's whole embedding with probability ``rate``.

  Upstream ``TextAttr(dropout_rate=0.2)`` multiplies the whole T5 tensor of a
  sample by Bernoulli(0.8), so dropped samples see all-zero text; this is what
  teaches the unconditional branch used by guidance.

  Args:
    rng: PRNG key.
    embeddings: text embeddings [B, X, E].
    rate: probability of dropping a sample's text.

  Returns:
    [B, X, E] embeddings, same dtype, dropped samples exactly zero.

  Raises:
    ValueError: if ``embeddings`` is not rank 3 or ``rate`` is outside [0, 1].
  """
  if embeddings.ndim != 3:
    raise ValueError(f"text embeddings must be [B, X, E], got shape {tuple(embeddings.shape)}")
  keep = text_keep_mask(rng, embeddings.shape[0], rate)
  return embeddings * keep[:, None, None].astype(embeddings.dtype)
