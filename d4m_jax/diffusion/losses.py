"""The Cosmos-Predict2 / Dream4manip reconstruction loss, in x0 and velocity form.

``L = loss_scale * mean_{B,T,H,W,C}(w(sigma) * (x0 - x0_pred)^2)`` with
``w = (1 + sigma)^2 / sigma^2`` and ``loss_scale = 10`` (cosmos_dit.md section
6; the paper's eq. recon). Since ``x0 - x0_pred = t * (F - (eps - x0))`` and
``w = 1 / t^2``, it equals ``loss_scale * MSE(F, eps - x0)``.

Conditioning frames have x0_pred = x0 (``denoise`` overwrites them), so their
error is zero, but they stay in the mean's denominator: a sample with two
conditioning frames out of T weighs its loss by (T - 2) / T. Both forms keep
that convention.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from d4m_jax.diffusion import conditioning as cond_lib
from d4m_jax.diffusion import preconditioning as precond

LOSS_SCALE = 10.0


def sigma_loss_weight(sigma: jax.Array) -> jax.Array:
  """Per-sample weight ``(1 + sigma)^2 / sigma^2 = 1 / t^2`` (any shape)."""
  return jnp.square((1.0 + sigma) / sigma)


def reconstruction_loss(
  x0: jax.Array, x0_pred: jax.Array, sigma: jax.Array, *, loss_scale: float = LOSS_SCALE
) -> tuple[jax.Array, jax.Array]:
  """Sigma-weighted x0 reconstruction loss.

  Args:
    x0: clean latent [B, T, H, W, C].
    x0_pred: denoised estimate [B, T, H, W, C] (ground truth on conditioning
      frames, as ``denoise`` returns it).
    sigma: noise level per sample [B].
    loss_scale: overall multiplier (upstream 10).

  Returns:
    ``(loss, per_sample)``: the scalar mean over B, T, H, W, C, and [B] per-sample
    means over T, H, W, C (their mean is ``loss``), float32.
  """
  precond.check_latent(x0, "x0")
  if x0_pred.shape != x0.shape:
    raise ValueError(f"x0_pred shape {tuple(x0_pred.shape)} must equal x0 {tuple(x0.shape)}")
  precond.check_sigma(sigma, x0.shape[0])
  err = jnp.square(x0.astype(jnp.float32) - x0_pred.astype(jnp.float32))
  weight = sigma_loss_weight(sigma.astype(jnp.float32))  # [B]
  per_sample = loss_scale * weight * err.mean(axis=(1, 2, 3, 4))
  return per_sample.mean(), per_sample


def velocity_loss(
  net_out: jax.Array,
  x0: jax.Array,
  eps: jax.Array,
  condition_mask: jax.Array | None = None,
  *,
  loss_scale: float = LOSS_SCALE,
) -> tuple[jax.Array, jax.Array]:
  """The same loss written as ``loss_scale * MSE(F, eps - x0)`` on non-conditioning frames.

  Args:
    net_out: raw network output F [B, T, H, W, C].
    x0: clean latent [B, T, H, W, C].
    eps: the noise that made ``x_sigma = x0 + sigma * eps``, [B, T, H, W, C].
    condition_mask: [B, T], 1 on conditioning frames (zero error there, still
      counted in the denominator); None for no conditioning.
    loss_scale: overall multiplier.

  Returns:
    ``(loss, per_sample)`` as in ``reconstruction_loss``.
  """
  precond.check_latent(x0, "x0")
  for name, a in (("net_out", net_out), ("eps", eps)):
    if a.shape != x0.shape:
      raise ValueError(f"{name} shape {tuple(a.shape)} must equal x0 {tuple(x0.shape)}")
  target = precond.velocity_target(x0.astype(jnp.float32), eps.astype(jnp.float32))
  err = jnp.square(net_out.astype(jnp.float32) - target)
  if condition_mask is not None:
    if condition_mask.shape != x0.shape[:2]:
      raise ValueError(
        f"condition_mask shape {tuple(condition_mask.shape)} must be [B, T] = {x0.shape[:2]}"
      )
    err = err * (1.0 - condition_mask.astype(jnp.float32))[:, :, None, None, None]
  per_sample = loss_scale * err.mean(axis=(1, 2, 3, 4))
  return per_sample.mean(), per_sample


def denoising_loss(
  net_fn: cond_lib.NetFn,
  x0: jax.Array,
  sigma: jax.Array,
  eps: jax.Array,
  condition: cond_lib.VideoCondition | None = None,
  *,
  loss_scale: float = LOSS_SCALE,
  sigma_conditional: float = cond_lib.SIGMA_CONDITIONAL,
) -> tuple[jax.Array, dict[str, Any]]:
  """Noises ``x0`` at ``sigma``, runs ``denoise`` and returns the reconstruction loss.

  This is the whole per-step objective of Cosmos post-training and of the
  paper's domain-adaptation term (with ``sigma`` from the matching draw).

  Args:
    net_fn: the network, see ``conditioning.NetFn``.
    x0: clean latent [B, T, H, W, C] float32.
    sigma: noise level per sample [B].
    eps: standard normal noise [B, T, H, W, C].
    condition: conditioning frames (usually ``VideoCondition`` with
      ``gt_latent = x0``), or None.
    loss_scale: overall multiplier.
    sigma_conditional: noise level reported for conditioning frames.

  Returns:
    ``(loss, aux)`` with aux ``{"per_sample": [B], "x0_pred": [B, T, H, W, C],
    "net_out": [B, T, H, W, C]}``.
  """
  x_sigma = precond.add_noise(x0, sigma, eps)
  out = cond_lib.denoise(net_fn, x_sigma, sigma, condition, sigma_conditional=sigma_conditional)
  loss, per_sample = reconstruction_loss(x0, out.x0, sigma, loss_scale=loss_scale)
  return loss, {"per_sample": per_sample, "x0_pred": out.x0, "net_out": out.net_out}
