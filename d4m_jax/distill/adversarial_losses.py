"""Hinge adversarial losses of latent adversarial distillation, and discriminator accuracy.

The paper's objectives, with D a sum over heads (ADD's form) of per-position logits:

  L_D = E[ReLU(1 - D(x'))] + E[ReLU(1 + D(x_hat'))],    L_G = E[-D(x_hat')].

Each head's expectation is a mean over batch and positions, optionally weighted: Video2World
conditioning frames are identical in the real and the generated latent, so they carry no signal
and are given weight 0 (``frame_weights``).
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp


def _weighted_mean(x: jax.Array, frame_weights: jax.Array | None) -> jax.Array:
  """Mean of [B, T, H, W] ``x`` with per-frame weights [B, T] (None: plain mean)."""
  x = x.astype(jnp.float32)
  if frame_weights is None:
    return jnp.mean(x)
  if frame_weights.shape != x.shape[:2]:
    raise ValueError(
      f"frame_weights shape {tuple(frame_weights.shape)} must be [B, T'] = {x.shape[:2]}"
    )
  w = jnp.broadcast_to(frame_weights.astype(jnp.float32)[:, :, None, None], x.shape)
  return jnp.sum(w * x) / jnp.maximum(jnp.sum(w), 1e-12)


def _check(logits: Sequence[jax.Array], name: str) -> None:
  if not logits:
    raise ValueError(f"{name}: need at least one head's logits")
  for i, l in enumerate(logits):
    if l.ndim != 4:
      raise ValueError(f"{name}: head {i} logits must be [B, T', H', W'], got {l.shape}")


def hinge_discriminator_loss(
  real_logits: Sequence[jax.Array],
  fake_logits: Sequence[jax.Array],
  frame_weights: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
  """``sum_k mean ReLU(1 - D_k(real)) + mean ReLU(1 + D_k(fake))``.

  Args:
    real_logits: per head [B, T', H', W'] logits on the re-noised clean latent x'.
    fake_logits: the same on the re-noised generated latent x_hat'.
    frame_weights: optional [B, T'] position weights (0 on conditioning frames).

  Returns:
    ``(loss, aux)``: scalar float32 and ``{"real": ..., "fake": ...}``, the two sums.
  """
  _check(real_logits, "hinge_discriminator_loss(real)")
  _check(fake_logits, "hinge_discriminator_loss(fake)")
  if len(real_logits) != len(fake_logits):
    raise ValueError(f"hinge_discriminator_loss: {len(real_logits)} real vs "
                     f"{len(fake_logits)} fake heads")
  real = sum(_weighted_mean(jax.nn.relu(1.0 - r), frame_weights) for r in real_logits)
  fake = sum(_weighted_mean(jax.nn.relu(1.0 + f), frame_weights) for f in fake_logits)
  return real + fake, {"real": real, "fake": fake}


def hinge_generator_loss(
  fake_logits: Sequence[jax.Array], frame_weights: jax.Array | None = None
) -> jax.Array:
  """``sum_k mean(-D_k(fake))``, scalar float32 (unbounded below, as in ADD / the paper)."""
  _check(fake_logits, "hinge_generator_loss")
  return sum(_weighted_mean(-f, frame_weights) for f in fake_logits)


def discriminator_accuracy(
  real_logits: Sequence[jax.Array],
  fake_logits: Sequence[jax.Array],
  frame_weights: jax.Array | None = None,
) -> dict[str, jax.Array]:
  """Fraction of positions D classifies right: real > 0 and fake < 0, over all heads.

  Returns:
    ``{"acc_real", "acc_fake", "acc", "logit_real", "logit_fake"}`` float32 scalars (the logits
    are head-averaged means).
  """
  n = len(real_logits)
  acc_real = sum(_weighted_mean((r > 0).astype(jnp.float32), frame_weights)
                 for r in real_logits) / n
  acc_fake = sum(_weighted_mean((f < 0).astype(jnp.float32), frame_weights)
                 for f in fake_logits) / n
  return {
    "acc_real": acc_real,
    "acc_fake": acc_fake,
    "acc": 0.5 * (acc_real + acc_fake),
    "logit_real": sum(_weighted_mean(r, frame_weights) for r in real_logits) / n,
    "logit_fake": sum(_weighted_mean(f, frame_weights) for f in fake_logits) / n,
  }
