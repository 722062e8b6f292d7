"""The world-model objective: Video2World denoising with the reconstruction loss.

One sample's loss: draw sigma (the Cosmos post-training law, or the paper's domain-adaptation
law log sigma ~ N(0, 1)), noise the clean latent, condition on its first 1-2 latent frames, drop
the text with probability 0.2, run the preconditioned DiT and score
``10 * mean(w(sigma) * (x0 - x0_hat)^2)`` with ``w = (1 + sigma)^2 / sigma^2`` (``cosmos_dit.md``
sections 6 and 8, the paper's eq. recon). Used by ``experiments.adapt`` and, as the auxiliary
domain-adaptation term, by distillation.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal, Mapping

import jax
import jax.numpy as jnp

from d4m_jax import diffusion
from d4m_jax import sharding as shd
from d4m_jax.models import dit

NoiseLaw = Literal["log_normal", "cosmos"]


@dataclasses.dataclass(frozen=True)
class WorldModelLossConfig:
  """Settings of ``world_model_loss``.

  Attributes:
    noise: "log_normal" (paper's domain adaptation: log sigma ~ N(log_mean, log_std)) or
      "cosmos" (log-normal times sqrt(T) with the 5% high-sigma branch).
    log_mean: mean of log sigma for "log_normal".
    log_std: std of log sigma for "log_normal".
    cosmos_noise: parameters of the "cosmos" law.
    loss_scale: overall loss multiplier (upstream 10).
    text_dropout: probability of zeroing a sample's text embedding (classifier-free guidance).
    min_condition_frames: fewest conditioning latent frames per sample.
    max_condition_frames: most conditioning latent frames per sample.
  """

  noise: NoiseLaw = "log_normal"
  log_mean: float = 0.0
  log_std: float = 1.0
  cosmos_noise: diffusion.CosmosNoiseConfig = diffusion.CosmosNoiseConfig()
  loss_scale: float = diffusion.LOSS_SCALE
  text_dropout: float = diffusion.TEXT_DROPOUT_RATE
  min_condition_frames: int = 1
  max_condition_frames: int = 2

  def __post_init__(self):
    if self.noise not in ("log_normal", "cosmos"):
      raise ValueError(f"WorldModelLossConfig.noise: expected log_normal|cosmos, got {self.noise!r}")


def make_net_fn(graphdef, params, text: jax.Array) -> diffusion.NetFn:
  """Closes the DiT over its parameters and text: ``(x_in, t [B, T], mask [B, T]) -> F`` fp32."""

  def net_fn(net_input, timesteps, condition_mask):
    out = dit.apply(graphdef, params, net_input, timesteps, text, condition_mask)
    return out.astype(jnp.float32)

  return net_fn


def draw_sigma(rng: jax.Array, batch: int, frames: int, cfg: WorldModelLossConfig) -> jax.Array:
  """One training sigma per sample, [B] float32, from the configured law."""
  if cfg.noise == "cosmos":
    return diffusion.draw_cosmos_sigma(rng, batch, frames, cfg.cosmos_noise)
  return diffusion.draw_log_normal_sigma(rng, batch, log_mean=cfg.log_mean, log_std=cfg.log_std)


def check_batch(batch: Mapping[str, Any]) -> None:
  """Raises a clear error unless ``batch`` has latent [B, T, H, W, C] and text [B, X, E]."""
  for key, ndim in (("latent", 5), ("text", 3)):
    if key not in batch:
      raise KeyError(f"world-model batch is missing {key!r}; has {sorted(batch)}")
    if batch[key].ndim != ndim:
      raise ValueError(f"batch[{key!r}] must have rank {ndim}, got shape {batch[key].shape}")
  if batch["latent"].shape[0] != batch["text"].shape[0]:
    raise ValueError(
      f"batch sizes differ: latent {batch['latent'].shape}, text {batch['text'].shape}"
    )


def world_model_loss(
  params, graphdef, batch: Mapping[str, jax.Array], rng: jax.Array, cfg: WorldModelLossConfig
) -> tuple[jax.Array, dict[str, jax.Array]]:
  """The denoising reconstruction loss of one batch.

  Args:
    params: DiT parameters (``nnx.State`` of ``nnx.Param``), differentiated.
    graphdef: the DiT graph definition (static).
    batch: ``{"latent": [B, T, H, W, 16] float32, "text": [B, X, E]}``.
    rng: per-step PRNG key.
    cfg: objective settings.

  Returns:
    ``(loss, aux)``: scalar float32 loss and namespaced metrics (``train/...``).
  """
  check_batch(batch)
  x0 = shd.constrain(batch["latent"].astype(jnp.float32), (shd.BATCH, shd.TIME))
  b, t = x0.shape[:2]
  k_sigma, k_eps, k_cond, k_text = jax.random.split(rng, 4)
  sigma = draw_sigma(k_sigma, b, t, cfg)
  eps = shd.constrain(diffusion.standard_normal(k_eps, x0.shape), (shd.BATCH, shd.TIME))
  condition = None
  if t > 1 and cfg.max_condition_frames > 0:
    condition = diffusion.draw_condition(
      k_cond, x0, min_frames=cfg.min_condition_frames, max_frames=cfg.max_condition_frames
    )
  text = diffusion.drop_text_embeddings(k_text, batch["text"], cfg.text_dropout)
  net_fn = make_net_fn(graphdef, params, text)
  loss, aux = diffusion.denoising_loss(
    net_fn, x0, sigma, eps, condition, loss_scale=cfg.loss_scale
  )
  metrics = {
    "train/loss": loss,
    "train/log_sigma_mean": jnp.mean(jnp.log(sigma)),
    # The same loss without the (1 + sigma)^2 / sigma^2 weight: a scale-free progress signal.
    "train/x0_mse": jnp.mean(jnp.square(aux["x0_pred"] - x0)),
  }
  return loss, metrics


def eval_loss(
  params, graphdef, batch: Mapping[str, jax.Array], cfg: WorldModelLossConfig, seed: int = 0
) -> dict[str, jax.Array]:
  """A deterministic validation loss: fixed noise, sigmas on a log grid, one condition frame.

  Unlike the training loss it has no sampling noise in sigma, eps or text dropout, so two
  parameter sets are comparable on the same batch.

  Returns:
    ``{"eval/loss": scalar}`` plus the unweighted ``eval/x0_mse``.
  """
  check_batch(batch)
  x0 = shd.constrain(batch["latent"].astype(jnp.float32), (shd.BATCH, shd.TIME))
  b, t = x0.shape[:2]
  sigma = jnp.exp(jnp.linspace(jnp.log(0.05), jnp.log(20.0), b)).astype(jnp.float32)
  eps = diffusion.standard_normal(jax.random.key(seed), x0.shape)
  condition = diffusion.make_condition(x0, 1) if t > 1 and cfg.max_condition_frames > 0 else None
  net_fn = make_net_fn(graphdef, params, batch["text"])
  loss, aux = diffusion.denoising_loss(net_fn, x0, sigma, eps, condition, loss_scale=cfg.loss_scale)
  return {"eval/loss": loss, "eval/x0_mse": jnp.mean(jnp.square(aux["x0_pred"] - x0))}
