"""The Cosmos-Predict2 teacher sampler: Karras sigmas + 2-step Adams-Bashforth in log sigma.

Upstream ``RectifiedFlowAB2Scheduler`` (shared/specs/cosmos_dit.md section 7):

* sigmas ``s_i = (s_max^(1/rho) + (i/N)(s_min^(1/rho) - s_max^(1/rho)))^rho``,
  i = 0..N, computed in float64 (N = 35, rho = 7, 80 -> 0.002);
* ``x = s_max * noise``;
* step 0, Euler in x0 form: ``x <- r x + (1 - r) x0_0`` with ``r = s_1 / s_0``;
* step i >= 1, exponential AB2 in ``lambda = -log sigma``:
  ``h = lambda_{i+1} - lambda_i``, ``c2 = (lambda_{i-1} - lambda_i) / h``,
  ``b1 = phi1(-h) - phi2(-h)/c2``, ``b2 = phi2(-h)/c2``,
  ``x <- e^{-h} x + h (b1 x0_i + b2 x0_{i-1})``;
* output ``x0_fn(x, s_N)``: N + 1 guided evaluations in all.

Both step kinds are the same linear update ``x <- decay x + w_cur x0_i + w_prev
x0_{i-1}`` (w_prev = 0 at step 0), so the coefficients are precomputed in
float64 on the host and the loop is one ``lax.scan``: the sampler traces the
network once however many steps it takes.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from d4m_jax.diffusion import conditioning as cond_lib
from d4m_jax.diffusion import preconditioning as precond


@dataclasses.dataclass(frozen=True)
class KarrasSchedule:
  """Karras sigma schedule of the teacher sampler (upstream ``SolverTimestampConfig``)."""

  num_steps: int = 35  # N solver steps; N + 1 sigmas and N + 1 network evaluations.
  sigma_min: float = 0.002  # last sigma, where the final clean x0 is evaluated.
  sigma_max: float = 80.0  # first sigma; the initial state is sigma_max * N(0, I).
  rho: float = 7.0  # Karras rho: larger puts more steps at low noise.

  def __post_init__(self):
    if self.num_steps < 1:
      raise ValueError(f"KarrasSchedule.num_steps must be >= 1, got {self.num_steps}")
    if not 0.0 < self.sigma_min < self.sigma_max:
      raise ValueError(
        f"KarrasSchedule needs 0 < sigma_min < sigma_max, got {self.sigma_min}, {self.sigma_max}"
      )
    if self.rho <= 0:
      raise ValueError(f"KarrasSchedule.rho must be > 0, got {self.rho}")

  def sigmas(self) -> np.ndarray:
    """The N + 1 sigmas, descending from sigma_max to sigma_min, float64 [N + 1]."""
    return karras_sigmas(self.num_steps, self.sigma_min, self.sigma_max, self.rho)


def karras_sigmas(
  num_steps: int, sigma_min: float = 0.002, sigma_max: float = 80.0, rho: float = 7.0
) -> np.ndarray:
  """Karras et al. sigmas in float64, ``[sigma_max, ..., sigma_min]``, shape [num_steps + 1]."""
  i = np.arange(num_steps + 1, dtype=np.float64)
  lo, hi = np.float64(sigma_min) ** (1.0 / rho), np.float64(sigma_max) ** (1.0 / rho)
  sigmas = (hi + i / num_steps * (lo - hi)) ** rho
  # Pin the ends: float64 round trips through the 1/rho power are off by ~1 ulp.
  sigmas[0], sigmas[-1] = sigma_max, sigma_min
  return sigmas


def _phi1(z: np.ndarray) -> np.ndarray:
  return np.expm1(z) / z


def _phi2(z: np.ndarray) -> np.ndarray:
  return (_phi1(z) - 1.0) / z


class StepCoefficients(NamedTuple):
  """Per-step linear update ``x <- decay x + w_cur x0_i + w_prev x0_{i-1}``; float64 [N]."""

  decay: np.ndarray
  w_cur: np.ndarray
  w_prev: np.ndarray


def ab2_coefficients(sigmas: np.ndarray) -> StepCoefficients:
  """Float64 coefficients of the Euler (step 0) + AB2 (steps >= 1) recursion.

  Args:
    sigmas: strictly decreasing positive sigmas [N + 1].

  Returns:
    ``StepCoefficients`` with arrays of length N.

  Raises:
    ValueError: if ``sigmas`` is not a strictly decreasing positive 1-D array of length >= 2.
  """
  s = np.asarray(sigmas, np.float64)
  if s.ndim != 1 or s.size < 2 or np.any(s <= 0) or np.any(np.diff(s) >= 0):
    raise ValueError(f"sigmas must be a strictly decreasing positive 1-D array, got {s}")
  lam = -np.log(s)
  h = lam[1:] - lam[:-1]  # [N], > 0
  decay = s[1:] / s[:-1]  # e^{-h}
  w_cur = 1.0 - decay  # Euler in x0 form
  w_prev = np.zeros_like(decay)
  if s.size > 2:
    hi = h[1:]
    c2 = (lam[:-2] - lam[1:-1]) / hi  # (lambda_{i-1} - lambda_i) / h, negative
    b1 = _phi1(-hi) - _phi2(-hi) / c2
    b2 = _phi2(-hi) / c2
    w_cur[1:] = hi * b1
    w_prev[1:] = hi * b2
  return StepCoefficients(decay=decay, w_cur=w_cur, w_prev=w_prev)


class Trajectory(NamedTuple):
  """Per-step sampler states; each [N, B, T, H, W, C]."""

  x: jax.Array  # state after step i (at sigma_{i+1}).
  x0: jax.Array  # guided x0 estimate evaluated at step i (at sigma_i).


def sample_ab2(
  x0_cond_fn: cond_lib.X0Fn,
  x0_uncond_fn: cond_lib.X0Fn | None,
  noise: jax.Array,
  *,
  guidance: float = 7.0,
  schedule: KarrasSchedule = KarrasSchedule(),
  condition: cond_lib.VideoCondition | None = None,
  return_trajectory: bool = False,
) -> jax.Array | tuple[jax.Array, Trajectory]:
  """Runs the Cosmos-Predict2 teacher sampler (N steps + a final clean evaluation).

  Args:
    x0_cond_fn: ``(x_sigma [B, T, H, W, C], sigma [B]) -> x0`` with the prompt,
      e.g. ``conditioning.make_x0_fn(net_fn, condition)``.
    x0_uncond_fn: the same with the negative prompt (same conditioning frames);
      None allowed when ``guidance == 0``, which also skips that pass.
    noise: standard normal [B, T, H, W, C] float32; the start is ``sigma_max * noise``.
    guidance: static float g in ``x0_c + g (x0_c - x0_u)``; 7 for V2W, 4 for T2I.
    schedule: the Karras schedule.
    condition: if given, the state is pinned to its ground truth on the
      conditioning frames at every step (see ``conditioning.pin_condition``).
    return_trajectory: also return the per-step states (memory N x the latent).

  Returns:
    The sample x0 [B, T, H, W, C] in ``noise``'s dtype, or ``(sample, Trajectory)``.

  Raises:
    ValueError: bad ``noise`` rank, or guidance without an unconditional function.
  """
  precond.check_latent(noise, "noise")
  x0_fn = cond_lib.guided_x0_fn(x0_cond_fn, x0_uncond_fn, guidance)
  dtype = noise.dtype
  b = noise.shape[0]
  sigmas = schedule.sigmas()
  coef = ab2_coefficients(sigmas)
  per_step = tuple(
    jnp.asarray(a.astype(np.float32)).astype(dtype)
    for a in (sigmas[:-1], coef.decay, coef.w_cur, coef.w_prev)
  )

  def step(carry, inputs):
    x, x0_prev = carry
    sigma_i, decay, w_cur, w_prev = inputs
    x0 = x0_fn(x, jnp.full((b,), sigma_i, dtype)).astype(dtype)
    x_next = cond_lib.pin_condition(decay * x + w_cur * x0 + w_prev * x0_prev, condition)
    return (x_next, x0), ((x_next, x0) if return_trajectory else None)

  x = cond_lib.pin_condition(jnp.asarray(sigmas[0], dtype) * noise, condition)
  (x, _), traj = jax.lax.scan(step, (x, jnp.zeros_like(x)), per_step)
  sample = x0_fn(x, jnp.full((b,), np.float32(sigmas[-1]), dtype)).astype(dtype)
  if return_trajectory:
    return sample, Trajectory(x=traj[0], x0=traj[1])
  return sample
