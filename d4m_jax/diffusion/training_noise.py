"""Training noise levels: the Cosmos-Predict2 distribution and the paper's log-normals.

* ``draw_cosmos_sigma``: upstream ``draw_training_sigma_and_epsilon``
  (shared/specs/cosmos_dit.md section 6): ``sigma = exp(N(p_mean, p_std))``,
  times ``sqrt(state_t)`` for video, and with probability ``high_sigma_ratio``
  replaced by ``exp(U(log 200, log 1e5))`` (video only).
* ``draw_log_normal_sigma``: Dream4manip's domain-adaptation noise
  ``log sigma ~ N(0, 1)`` (section "Reconstruction Loss and Domain
  Adaptation"); ``draw_discriminator_sigma`` is the same law for the
  discriminator's re-noising level sigma'.

All draws give one sigma per sample, shape [B] float32.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from d4m_jax.diffusion import preconditioning as precond


@dataclasses.dataclass(frozen=True)
class CosmosNoiseConfig:
  """The Cosmos-Predict2 training sigma distribution (post-training V2W values)."""

  p_mean: float = 0.0  # mean of log sigma before the video multiplier.
  p_std: float = 1.0  # std of log sigma.
  adjust_video_noise: bool = True  # multiply video (T > 1) sigmas by the multiplier below.
  # Video sigma multiplier; None means sqrt(T) with T the latent frames of the batch
  # (upstream sqrt(state_t): sqrt(24) at 16 fps, 4 at 10 fps).
  video_noise_multiplier: float | None = None
  high_sigma_ratio: float = 0.05  # probability of the log-uniform high branch (video only).
  high_sigma_min: float = 200.0  # lower end of the high branch.
  high_sigma_max: float = 1e5  # upper end of the high branch.

  def __post_init__(self):
    if self.p_std < 0:
      raise ValueError(f"CosmosNoiseConfig.p_std must be >= 0, got {self.p_std}")
    if not 0.0 <= self.high_sigma_ratio <= 1.0:
      raise ValueError(
        f"CosmosNoiseConfig.high_sigma_ratio must be in [0, 1], got {self.high_sigma_ratio}"
      )
    if not 0.0 < self.high_sigma_min < self.high_sigma_max:
      raise ValueError(
        "CosmosNoiseConfig needs 0 < high_sigma_min < high_sigma_max, got "
        f"{self.high_sigma_min}, {self.high_sigma_max}"
      )
    if self.video_noise_multiplier is not None and self.video_noise_multiplier <= 0:
      raise ValueError(
        f"CosmosNoiseConfig.video_noise_multiplier must be > 0, got {self.video_noise_multiplier}"
      )


def draw_cosmos_sigma(
  rng: jax.Array,
  batch_size: int,
  num_latent_frames: int,
  config: CosmosNoiseConfig = CosmosNoiseConfig(),
) -> jax.Array:
  """Draws training sigmas from the Cosmos-Predict2 distribution.

  A batch with one latent frame (``num_latent_frames == 1``) is an image batch:
  no multiplier and no high branch (the T2I law).

  Args:
    rng: PRNG key.
    batch_size: B.
    num_latent_frames: T of the batch; sets image vs video and, by default, the
      multiplier sqrt(T).
    config: distribution parameters.

  Returns:
    sigma [B] float32, one per sample.
  """
  if num_latent_frames < 1:
    raise ValueError(f"num_latent_frames must be >= 1, got {num_latent_frames}")
  k_base, k_branch, k_high = jax.random.split(rng, 3)
  log_sigma = config.p_mean + config.p_std * jax.random.normal(k_base, (batch_size,), jnp.float32)
  sigma = jnp.exp(log_sigma)
  if num_latent_frames == 1:
    return sigma
  if config.adjust_video_noise:
    mult = config.video_noise_multiplier
    if mult is None:
      mult = math.sqrt(num_latent_frames)
    sigma = sigma * mult
  if config.high_sigma_ratio > 0:
    log_high = jax.random.uniform(
      k_high,
      (batch_size,),
      jnp.float32,
      minval=math.log(config.high_sigma_min),
      maxval=math.log(config.high_sigma_max),
    )
    use_high = jax.random.bernoulli(k_branch, config.high_sigma_ratio, (batch_size,))
    sigma = jnp.where(use_high, jnp.exp(log_high), sigma)
  return sigma


def draw_log_normal_sigma(
  rng: jax.Array, batch_size: int, *, log_mean: float = 0.0, log_std: float = 1.0
) -> jax.Array:
  """Draws ``sigma`` with ``log sigma ~ N(log_mean, log_std^2)``, shape [B] float32.

  With the defaults this is the paper's domain-adaptation noise for the
  auxiliary reconstruction loss.
  """
  return jnp.exp(log_mean + log_std * jax.random.normal(rng, (batch_size,), jnp.float32))


def draw_discriminator_sigma(rng: jax.Array, batch_size: int) -> jax.Array:
  """Discriminator re-noising level sigma' with ``log sigma' ~ N(0, 1)``, shape [B] float32.

  Real latents x0 and generated x0_hat are both diffused to ``x + sigma' eps``
  before the frozen-DiT discriminator, whose features are more informative on
  moderately noisy inputs than on clean ones (paper, "Latent Adversarial
  Distillation"). Use the same sigma' (and eps) for the real and the fake of a
  sample if the two should be judged at equal noise.
  """
  return draw_log_normal_sigma(rng, batch_size, log_mean=0.0, log_std=1.0)


def draw_noisy_latent(
  rng: jax.Array, x0: jax.Array, sigma: jax.Array
) -> tuple[jax.Array, jax.Array]:
  """Draws ``eps ~ N(0, I)`` in float32 and returns ``(x0 + sigma * eps, eps)``.

  Args:
    rng: PRNG key.
    x0: clean latent [B, T, H, W, C].
    sigma: noise level per sample [B].

  Returns:
    ``(x_sigma, eps)``, both [B, T, H, W, C] in ``x0``'s dtype.
  """
  precond.check_latent(x0, "x0")
  eps = precond.standard_normal(rng, x0.shape).astype(x0.dtype)
  return precond.add_noise(x0, sigma, eps), eps
