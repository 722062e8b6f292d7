"""Sampling a DiT from its parameters: the teacher (AB2, 35/10/5/1 steps) and the student
(few-step, 1..T_g steps, deterministic or stochastic), both Video2World-conditioned.

Thin closures over ``diffusion.sample_ab2`` / ``diffusion.sample_few_step``: they bind the
network parameters and the text, build the conditioning frames from the ground-truth latent,
and (teacher only) add the unconditional pass for classifier-free guidance with zeroed text,
the negative prompt the text dropout of training taught.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from d4m_jax import diffusion
from d4m_jax.training import world_model_loss as wml


def _condition(gt_latent: jax.Array | None, num_condition_frames: int):
  if gt_latent is None or num_condition_frames == 0:
    return None
  return diffusion.make_condition(gt_latent.astype(jnp.float32), num_condition_frames)


def teacher_sample(
  graphdef,
  params,
  noise: jax.Array,
  text: jax.Array,
  gt_latent: jax.Array | None = None,
  *,
  num_steps: int = 35,
  num_condition_frames: int = 1,
  guidance: float = 0.0,
) -> jax.Array:
  """The Cosmos teacher sampler (Karras sigmas + AB2), ``num_steps`` solver steps.

  Args:
    graphdef, params: the DiT.
    noise: standard normal [B, T, H, W, C] float32.
    text: text embeddings [B, X, E].
    gt_latent: clean latent [B, T, H, W, C] whose first frames condition the sample.
    num_steps: N (N + 1 network evaluations; (N + 1) x 2 with guidance).
    num_condition_frames: conditioning latent frames (0: unconditioned).
    guidance: g of ``x0_c + g (x0_c - x0_u)``; the unconditional pass uses zero text.

  Returns:
    The sampled latent [B, T, H, W, C] float32.
  """
  condition = _condition(gt_latent, num_condition_frames)
  x0_c = diffusion.make_x0_fn(wml.make_net_fn(graphdef, params, text), condition)
  x0_u = None
  if guidance:
    x0_u = diffusion.make_x0_fn(wml.make_net_fn(graphdef, params, jnp.zeros_like(text)),
                                condition)
  return diffusion.sample_ab2(
    x0_c, x0_u, noise, guidance=guidance,
    schedule=diffusion.KarrasSchedule(num_steps=num_steps), condition=condition,
  )


def student_sample(
  graphdef,
  params,
  noise: jax.Array,
  text: jax.Array,
  gt_latent: jax.Array | None = None,
  rng: jax.Array | None = None,
  *,
  num_steps: int = 8,
  schedule: diffusion.FewStepSchedule = diffusion.FewStepSchedule(),
  deterministic: bool = True,
  num_condition_frames: int = 1,
) -> jax.Array:
  """The distilled generator's few-step sampler over its trained levels.

  Args:
    graphdef, params: the student DiT.
    noise: standard normal [B, T, H, W, C] float32.
    text: text embeddings [B, X, E].
    gt_latent: clean latent for the conditioning frames.
    rng: re-noising key (needed when stochastic with more than one step).
    num_steps: 1..T_g network evaluations.
    schedule: the levels the generator was distilled on.
    deterministic: re-noise with the predicted eps (DDIM-like) instead of fresh noise.
    num_condition_frames: conditioning latent frames.

  Returns:
    The sampled latent [B, T, H, W, C] float32.
  """
  condition = _condition(gt_latent, num_condition_frames)
  x0_fn = diffusion.make_x0_fn(wml.make_net_fn(graphdef, params, text), condition)
  return diffusion.sample_few_step(
    x0_fn, noise, rng, num_steps=num_steps, schedule=schedule, deterministic=deterministic,
    condition=condition,
  )
