"""The few-step (distilled generator) noise schedule and sampler of Dream4manip.

Schedule (the paper's eq. gen-sigma), a discrete set of T_g levels:

  sigma_t = (s_min^(1/p) + (t / T_g) (s_max^(1/p) - s_min^(1/p)))^p,   t = 1, ..., T_g.

Index convention (the paper writes the set as {sigma_1, ..., sigma_T_g}):
* ``t`` runs 1..T_g; ``t = T_g`` is ``sigma_max`` (the level the sampler starts
  at from pure noise), ``t = 1`` is the lowest level, which is above
  ``sigma_min``: ``t = 0`` would give ``sigma_min`` itself, and that is not a
  level (denoising at 0.002 is close to the identity, nothing to distil);
* arrays are stored ascending, ``sigmas[t - 1] = sigma_t``;
* with ``p = rho`` and ``T_g = N``, level t equals Karras sigma ``s_{N - t}`` of
  ``ab2_sampler.karras_sigmas(N)``, i.e. the set is the top N sigmas of an
  N-step Karras schedule.

``p`` defaults to 7, the Karras / EDM rho: the paper gives no value, and
SF-V, whose recipe this follows, samples the generator sigma from the EDM
(Karras, rho = 7) schedule (training_stack.md section 1.4).

The sampler (like Cosmos' distilled T2I pipeline, cosmos_dit.md section 7) runs
n <= T_g of these levels, highest first: ``x0 = x0_fn(x, sigma_i)``, then
``x = x0 + sigma_{i+1} eps`` with fresh noise (or, deterministically, the
predicted eps), and returns the last x0.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from d4m_jax.diffusion import conditioning as cond_lib
from d4m_jax.diffusion import preconditioning as precond


@dataclasses.dataclass(frozen=True)
class FewStepSchedule:
  """The generator's discrete sigma levels (eq. gen-sigma)."""

  num_levels: int = 8  # T_g, the paper's default; the most steps the sampler can take.
  sigma_min: float = 0.002  # sigma at t = 0 (not itself a level).
  sigma_max: float = 80.0  # sigma at t = T_g, the top level.
  p: float = 7.0  # spacing exponent; larger puts more levels at low noise.

  def __post_init__(self):
    if self.num_levels < 1:
      raise ValueError(f"FewStepSchedule.num_levels must be >= 1, got {self.num_levels}")
    if not 0.0 < self.sigma_min < self.sigma_max:
      raise ValueError(
        f"FewStepSchedule needs 0 < sigma_min < sigma_max, got {self.sigma_min}, {self.sigma_max}"
      )
    if self.p <= 0:
      raise ValueError(f"FewStepSchedule.p must be > 0, got {self.p}")

  def sigmas(self) -> np.ndarray:
    """Levels ascending, ``sigmas[t - 1] = sigma_t`` for t = 1..T_g; float64 [T_g]."""
    return few_step_sigmas(self.num_levels, self.sigma_min, self.sigma_max, self.p)


def few_step_sigmas(
  num_levels: int = 8, sigma_min: float = 0.002, sigma_max: float = 80.0, p: float = 7.0
) -> np.ndarray:
  """Eq. gen-sigma in float64 for t = 1..T_g, ascending (last entry sigma_max), [T_g]."""
  t = np.arange(1, num_levels + 1, dtype=np.float64)
  lo, hi = np.float64(sigma_min) ** (1.0 / p), np.float64(sigma_max) ** (1.0 / p)
  sigmas = (lo + t / num_levels * (hi - lo)) ** p
  sigmas[-1] = sigma_max  # exact top level despite the 1/p power round trip
  return sigmas


def few_step_levels(num_steps: int, num_levels: int) -> tuple[int, ...]:
  """Picks ``num_steps`` levels t in 1..T_g, evenly spaced, highest first.

  The first is always T_g (sigma_max); for ``num_steps >= 2`` the last is 1.
  E.g. T_g = 8: n = 1 -> (8,), n = 2 -> (8, 1), n = 4 -> (8, 6, 3, 1), n = 8 -> 8..1.

  Raises:
    ValueError: unless 1 <= num_steps <= num_levels.
  """
  if not 1 <= num_steps <= num_levels:
    raise ValueError(
      f"num_steps={num_steps} must be in [1, T_g={num_levels}]: the few-step sampler "
      "only visits the generator's trained sigma levels"
    )
  if num_steps == 1:
    return (num_levels,)
  # Spacing is >= 1, so round-half-up keeps the picks distinct.
  pos = np.linspace(num_levels, 1, num_steps)
  return tuple(int(math.floor(v + 0.5)) for v in pos)


def _check_levels(levels: Sequence[int], num_levels: int) -> tuple[int, ...]:
  levels = tuple(int(v) for v in levels)
  ok = len(levels) >= 1 and all(1 <= v <= num_levels for v in levels)
  ok = ok and all(a > b for a, b in zip(levels, levels[1:]))
  if not ok:
    raise ValueError(
      f"levels {levels} must be strictly decreasing integers in [1, T_g={num_levels}]"
    )
  return levels


def draw_generator_sigma(
  rng: jax.Array,
  batch_size: int,
  schedule: FewStepSchedule = FewStepSchedule(),
  probs: Sequence[float] | None = None,
) -> tuple[jax.Array, jax.Array]:
  """Draws the distillation generator's training sigma from the discrete levels.

  Args:
    rng: PRNG key.
    batch_size: B.
    schedule: the levels.
    probs: optional probabilities of levels t = 1..T_g (ascending sigma), length
      T_g, non-negative, summing to 1; uniform when None.

  Returns:
    ``(sigma, level)``: sigma [B] float32 and the level t [B] int32 in 1..T_g.

  Raises:
    ValueError: ``probs`` of the wrong length, negative, or not summing to 1.
  """
  t_g = schedule.num_levels
  if probs is None:
    p = None
  else:
    p = np.asarray(probs, np.float64)
    if p.shape != (t_g,) or np.any(p < 0) or not np.isclose(p.sum(), 1.0, atol=1e-6):
      raise ValueError(
        f"probs must be T_g={t_g} non-negative values summing to 1 (levels t = 1..T_g), got {probs}"
      )
    p = jnp.asarray(p.astype(np.float32))
  idx = jax.random.choice(rng, t_g, (batch_size,), p=p).astype(jnp.int32)
  sigmas = jnp.asarray(schedule.sigmas().astype(np.float32))
  return sigmas[idx], idx + 1


def sample_few_step(
  x0_fn: cond_lib.X0Fn,
  noise: jax.Array,
  rng: jax.Array | None = None,
  *,
  num_steps: int | None = None,
  schedule: FewStepSchedule = FewStepSchedule(),
  levels: Sequence[int] | None = None,
  deterministic: bool = False,
  condition: cond_lib.VideoCondition | None = None,
  x0_uncond_fn: cond_lib.X0Fn | None = None,
  guidance: float = 0.0,
  return_trajectory: bool = False,
) -> jax.Array | tuple[jax.Array, jax.Array]:
  """Few-step sampling with the distilled generator, from ``sigma_max * noise``.

  Step i at level sigma_i computes ``x0_i = x0_fn(x, sigma_i)`` and moves to the
  next level with ``x = x0_i + sigma_{i+1} eps``: fresh ``eps ~ N(0, I)``, or
  with ``deterministic=True`` the predicted ``eps = (x - x0_i) / sigma_i``
  (DDIM-like; equal to an Euler step in x0 form). After the last step the
  next sigma is 0 and the result is the last x0.

  Args:
    x0_fn: ``(x_sigma [B, T, H, W, C], sigma [B]) -> x0`` of the generator.
    noise: standard normal [B, T, H, W, C] float32.
    rng: PRNG key for the re-noising; may be None if ``deterministic`` or one step.
    num_steps: n <= T_g; levels from ``few_step_levels``. Default T_g. Ignored if
      ``levels`` is given.
    schedule: the generator's levels.
    levels: explicit level indices t (strictly decreasing, in 1..T_g).
    deterministic: re-noise with the predicted eps instead of fresh noise.
    condition: if given, the state is pinned to the ground truth on the
      conditioning frames (``conditioning.pin_condition``).
    x0_uncond_fn: unconditional x0 function, only needed with ``guidance != 0``
      (distilled models normally run unguided).
    guidance: static float g of ``x0_c + g (x0_c - x0_u)``.
    return_trajectory: also return the per-step x0 estimates [n, B, T, H, W, C].

  Returns:
    The sample [B, T, H, W, C] in ``noise``'s dtype, or ``(sample, x0_per_step)``.

  Raises:
    ValueError: ``num_steps`` > T_g or < 1, bad ``levels``, or a missing ``rng``.
  """
  precond.check_latent(noise, "noise")
  if levels is None:
    levels = few_step_levels(
      schedule.num_levels if num_steps is None else num_steps, schedule.num_levels
    )
  levels = _check_levels(levels, schedule.num_levels)
  n = len(levels)
  stochastic = not deterministic and n > 1
  if stochastic and rng is None:
    raise ValueError("sample_few_step needs an rng for fresh re-noising (or deterministic=True)")
  guided = cond_lib.guided_x0_fn(x0_fn, x0_uncond_fn, guidance)
  dtype = noise.dtype
  b = noise.shape[0]
  all_sigmas = schedule.sigmas()
  sig = np.array([all_sigmas[t - 1] for t in levels] + [0.0], np.float64)
  keys = jax.random.split(rng, n) if stochastic else jnp.zeros((n,), jnp.uint32)

  def step(x, inputs):
    sigma_i, sigma_next, key = inputs
    x0 = guided(x, jnp.full((b,), sigma_i, dtype)).astype(dtype)
    if stochastic:
      eps = precond.standard_normal(key, x.shape).astype(dtype)
    else:
      eps = precond.eps_from_x0(x, x0, jnp.full((b,), sigma_i, dtype))
    # sigma_next = 0 after the last level: x becomes exactly x0 (0 * finite = 0).
    x_next = cond_lib.pin_condition(x0 + sigma_next * eps, condition)
    return x_next, (x0 if return_trajectory else None)

  inputs = (
    jnp.asarray(sig[:-1].astype(np.float32)).astype(dtype),
    jnp.asarray(sig[1:].astype(np.float32)).astype(dtype),
    keys,
  )
  x = cond_lib.pin_condition(jnp.asarray(sig[0], dtype) * noise, condition)
  x, x0s = jax.lax.scan(step, x, inputs)
  if return_trajectory:
    return x, x0s
  return x
