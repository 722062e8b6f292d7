"""Training loss and evaluation metrics of the video VAE.

The loss is a pixel reconstruction term (L1 and/or L2 on [-1, 1] pixels), an optional edge
term (L1 between the spatial finite differences of reconstruction and target, a cheap stand-in
for a perceptual loss that rewards sharp edges), and a small KL term of the diagonal-Gaussian
posterior against N(0, 1), averaged per latent element. The reconstruction decodes a
reparameterised sample; evaluation decodes the posterior mean (what ``encode`` returns).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax
import jax.numpy as jnp
from flax import nnx

from d4m_jax.metrics import image_quality
from d4m_jax.tokenizer import vae


@dataclasses.dataclass(frozen=True)
class TokenizerLossConfig:
  """Weights of the loss terms.

  Attributes:
    l1_weight: mean absolute error on [-1, 1] pixels.
    l2_weight: mean squared error on [-1, 1] pixels.
    edge_weight: L1 between horizontal / vertical pixel differences (0 disables).
    kl_weight: KL(q(z|x) || N(0, I)) per latent element; small, so the latent stays informative.
  """

  l1_weight: float = 1.0
  l2_weight: float = 0.0
  edge_weight: float = 0.0
  kl_weight: float = 1e-6


def _edges(x: jax.Array) -> tuple[jax.Array, jax.Array]:
  # Finite differences along H and W of [B, T, H, W, C].
  return x[:, :, 1:] - x[:, :, :-1], x[:, :, :, 1:] - x[:, :, :, :-1]


def kl_divergence(mu: jax.Array, logvar: jax.Array) -> jax.Array:
  """Mean over elements of ``0.5 (mu^2 + e^logvar - 1 - logvar)``."""
  logvar = jnp.clip(logvar, -30.0, 20.0)
  return jnp.mean(0.5 * (jnp.square(mu) + jnp.exp(logvar) - 1.0 - logvar))


def reconstruction_terms(recon: jax.Array, target: jax.Array) -> dict[str, jax.Array]:
  """``{"l1", "l2", "edge"}`` means between [B, T, H, W, 3] float videos."""
  err = recon - target
  (rh, rw), (th, tw) = _edges(recon), _edges(target)
  edge = 0.5 * (jnp.mean(jnp.abs(rh - th)) + jnp.mean(jnp.abs(rw - tw)))
  return {"l1": jnp.mean(jnp.abs(err)), "l2": jnp.mean(jnp.square(err)), "edge": edge}


def tokenizer_loss(
  params: Any,
  graphdef: Any,
  batch: Mapping[str, jax.Array],
  rng: jax.Array,
  cfg: TokenizerLossConfig,
) -> tuple[jax.Array, dict[str, jax.Array]]:
  """The VAE training loss on ``batch["video"]`` [B, 1 + 4k, H, W, 3] (uint8 or [-1, 1]).

  Args:
    params: model parameters (``nnx.State``); graphdef: the ``VideoVAE`` graph.
    batch: ``{"video": ...}``.
    rng: key of the reparameterisation noise.
    cfg: term weights.

  Returns:
    ``(loss, metrics)`` with ``train/{l1, l2, edge, kl, psnr}`` (PSNR on [-1, 1], range 2).
  """
  model = nnx.merge(graphdef, params)
  target = vae.pixels_to_unit(batch["video"])
  with jax.named_scope("forward"):
    recon, mu, logvar = model(target, rng)
  terms = reconstruction_terms(recon, target)
  kl = kl_divergence(mu, logvar)
  loss = (cfg.l1_weight * terms["l1"] + cfg.l2_weight * terms["l2"]
          + cfg.edge_weight * terms["edge"] + cfg.kl_weight * kl)
  metrics = {f"train/{k}": v for k, v in terms.items()}
  metrics["train/kl"] = kl
  metrics["train/psnr"] = 10.0 * jnp.log10(4.0 / terms["l2"])
  return loss, metrics


def eval_metrics(
  params: Any, graphdef: Any, batch: Mapping[str, jax.Array], cfg: TokenizerLossConfig
) -> dict[str, jax.Array]:
  """Deterministic metrics of posterior-mean reconstructions.

  ``eval/loss`` is the loss without the KL term and without sampling; ``eval/psnr`` and
  ``eval/ssim`` compare uint8-quantised reconstructions with the uint8 targets (range 255),
  averaged over every frame of every clip.
  """
  model = nnx.merge(graphdef, params)
  target = vae.pixels_to_unit(batch["video"])
  recon, _, _ = model(target, None)
  terms = reconstruction_terms(recon, target)
  loss = (cfg.l1_weight * terms["l1"] + cfg.l2_weight * terms["l2"]
          + cfg.edge_weight * terms["edge"])
  recon8, target8 = vae.unit_to_uint8(recon), vae.unit_to_uint8(target)
  out = {f"eval/{k}": v for k, v in terms.items()}
  out["eval/loss"] = loss
  # PSNR of the whole batch's MSE (finite even if one frame happens to be reproduced exactly).
  mse = jnp.mean(jnp.square(recon8.astype(jnp.float32) - target8.astype(jnp.float32)))
  out["eval/psnr"] = 10.0 * jnp.log10(255.0**2 / jnp.maximum(mse, 1e-10))
  if min(target.shape[2:4]) >= 11:
    out["eval/ssim"] = jnp.mean(image_quality.ssim(recon8, target8, 255.0))
  return out
