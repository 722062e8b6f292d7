"""The action model's loss: masked L1 on the chunk plus the CVAE's KL term (ACT)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from d4m_jax.act.model import ActOutput
from d4m_jax.tokenizer.losses import kl_divergence


def masked_l1(pred: jax.Array, target: jax.Array, is_pad: jax.Array) -> jax.Array:
  """Mean |pred - target| over the valid (non-pad) elements.

  The original ACT averages over *all* elements, padded ones included, so a chunk near the
  episode end (mostly padding) weighs less and the loss scale depends on how often samples hit
  the end. LeRobot divides by the number of valid elements instead, which keeps every real
  action equally weighted; we follow LeRobot.

  Args:
    pred, target: [B, C, A].
    is_pad: [B, C] bool, True on padded steps.

  Returns:
    float32 scalar (0 when every step is padding).
  """
  valid = (~is_pad)[..., None].astype(jnp.float32)
  err = jnp.abs(pred.astype(jnp.float32) - target.astype(jnp.float32)) * valid
  count = jnp.sum(valid) * pred.shape[-1]
  return jnp.sum(err) / jnp.maximum(count, 1.0)


def act_loss(out: ActOutput, actions: jax.Array, is_pad: jax.Array,
             kl_weight: float) -> tuple[jax.Array, dict[str, jax.Array]]:
  """``l1 + kl_weight * KL``.

  Args:
    out: model output (``mu`` / ``logvar`` None without the CVAE posterior: KL = 0).
    actions: [B, C, A] normalised target chunk.
    is_pad: [B, C] bool.
    kl_weight: weight of the KL term (ACT: 10).

  Returns:
    ``(loss, {"train/l1", "train/kl"})``, float32 scalars. KL is ACT's
    sum over the latent of -0.5 (1 + logvar - mu^2 - e^logvar), averaged over the batch.

  Raises:
    ValueError: shapes of ``out.actions``, ``actions`` and ``is_pad`` disagree.
  """
  if out.actions.shape != actions.shape or is_pad.shape != actions.shape[:2]:
    raise ValueError(f"act_loss: predicted {out.actions.shape}, target actions {actions.shape} "
                     f"and is_pad {is_pad.shape} must be [B, C, A], [B, C, A], [B, C]")
  l1 = masked_l1(out.actions, actions, is_pad)
  if out.mu is None:
    kl = jnp.zeros([], jnp.float32)
  else:
    # kl_divergence is the mean over all B x latent elements; x latent gives ACT's reduction.
    kl = kl_divergence(out.mu, out.logvar) * out.mu.shape[-1]
  return l1 + kl_weight * kl, {"train/l1": l1, "train/kl": kl}
