"""The Cosmos / LDM "lambda-linear" learning-rate schedule as an optax schedule.

Upstream (``LambdaLinearScheduler`` wrapped in ``torch.optim.lr_scheduler.LambdaLR``)
multiplies a base learning rate by a piecewise-linear factor ``f(n)`` made of
cycles. Each cycle ``c`` has a warm-up length ``W_c``, a total length ``L_c``
and three levels ``f_start``, ``f_max``, ``f_min``:

  cum = cumsum([0] + cycle_lengths)
  c   = the first cycle with n <= cum[c + 1]   (a boundary step belongs to the
                                                earlier cycle, as LDM's
                                                ``find_in_interval``)
  n_c = n - cum[c]
  f   = f_start + (f_max - f_start) * n_c / W_c                if n_c < W_c
  f   = f_min + (f_max - f_min) * (L_c - n_c) / (L_c - W_c)     otherwise

``LambdaLR`` evaluates ``f`` at the number of completed ``scheduler.step()``
calls, which upstream makes once per optimizer step, so the k-th optimizer step
(0-based) uses ``f(k)``. optax evaluates a schedule at the transformation's
update count before incrementing it, i.e. also ``f(k)`` for the k-th update:
the two agree step for step.

Past the last cycle upstream's lookup returns None and the job crashes. Here a
Python / NumPy integer step past the end raises ``ValueError`` (so host-side
code sees the same failure, with a message), while a traced or ``jax.Array``
step is clamped to the last step and holds the final value ``f_min`` of the
last cycle (an XLA program cannot raise).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

Schedule = Callable[[Any], Any]


def _as_tuple(name: str, value: Any, kind: type) -> tuple:
  if isinstance(value, (int, float, np.integer, np.floating)):
    value = (value,)
  try:
    return tuple(kind(v) for v in value)
  except (TypeError, ValueError) as e:
    raise TypeError(
      f"LambdaLinear.{name}: expected a sequence of {kind.__name__}, got {value!r}"
    ) from e


@dataclasses.dataclass(frozen=True)
class LambdaLinear:
  """Per-cycle parameters of the lambda-linear factor (all sequences of one length).

  Lists (e.g. from a ConfigDict) and scalars are accepted and stored as tuples,
  so the config stays hashable and usable as a static jit argument.

  Attributes:
    warm_up_steps: W_c, warm-up steps of each cycle (>= 0).
    cycle_lengths: L_c, total steps of each cycle, warm-up included (> W_c).
    f_start: factor at the start of each cycle's warm-up.
    f_max: factor at the end of the warm-up (peak).
    f_min: factor at the end of the cycle.
  """

  warm_up_steps: Sequence[int] = (0,)
  cycle_lengths: Sequence[int] = (1000,)
  f_start: Sequence[float] = (1e-6,)
  f_max: Sequence[float] = (0.6,)
  f_min: Sequence[float] = (0.0,)

  def __post_init__(self):
    fields = {
      "warm_up_steps": int,
      "cycle_lengths": int,
      "f_start": float,
      "f_max": float,
      "f_min": float,
    }
    for name, kind in fields.items():
      object.__setattr__(self, name, _as_tuple(name, getattr(self, name), kind))
    lengths = {name: len(getattr(self, name)) for name in fields}
    if len(set(lengths.values())) != 1 or not self.cycle_lengths:
      raise ValueError(
        f"LambdaLinear: all per-cycle lists need the same non-zero length, got {lengths}"
      )
    for c, (w, l) in enumerate(zip(self.warm_up_steps, self.cycle_lengths)):
      # L == W would divide by zero in the decay branch at n_c == L.
      if w < 0 or l <= w:
        raise ValueError(
          f"LambdaLinear cycle {c}: need 0 <= warm_up_steps < cycle_lengths, got W={w}, L={l}"
        )

  @property
  def num_cycles(self) -> int:
    return len(self.cycle_lengths)

  @property
  def last_step(self) -> int:
    """The last step with a defined factor: ``sum(cycle_lengths)``."""
    return int(sum(self.cycle_lengths))

  def factor(self, step: Any) -> Any:
    """The multiplier ``f(step)``.

    Args:
      step: a Python / NumPy int (exact float64 arithmetic, raises past the end)
        or an integer ``jax.Array`` / tracer of any shape (float32, clamped).

    Returns:
      A Python float for a host int, else a float32 array of ``step``'s shape.

    Raises:
      ValueError: a host int step is negative or past ``last_step``.
      TypeError: an array step is not of an integer dtype.
    """
    if isinstance(step, (int, np.integer)) and not isinstance(step, bool):
      return self._factor_host(int(step))
    return self._factor_array(step)

  def _factor_host(self, n: int) -> float:
    if n < 0:
      raise ValueError(f"lambda-linear schedule: step {n} is negative")
    start = 0
    for c, length in enumerate(self.cycle_lengths):
      if n <= start + length:  # Boundary step belongs to the earlier cycle.
        n_c = n - start
        w, f0, f1, f2 = self.warm_up_steps[c], self.f_start[c], self.f_max[c], self.f_min[c]
        if n_c < w:
          return f0 + (f1 - f0) * n_c / w
        return f2 + (f1 - f2) * (length - n_c) / (length - w)
      start += length
    raise ValueError(
      f"lambda-linear schedule: step {n} is past the last step {self.last_step} "
      f"(sum of cycle_lengths {self.cycle_lengths}); upstream crashes here too. "
      "Lengthen cycle_lengths or stop training at the last step."
    )

  def _factor_array(self, step: Any) -> jax.Array:
    step = jnp.asarray(step)
    if not jnp.issubdtype(step.dtype, jnp.integer):
      raise TypeError(
        f"lambda-linear schedule: step must be an integer array, got dtype {step.dtype}"
      )
    # Cumulative boundaries in exact Python ints, clipped to the step dtype: a
    # step of that dtype can never exceed its max, so comparisons are unchanged
    # even for upstream's 1e13-step "infinite" cycles.
    top = np.iinfo(step.dtype).max
    cum = np.minimum(np.cumsum([0] + list(self.cycle_lengths), dtype=np.int64), top)
    cum = jnp.asarray(cum.astype(step.dtype))
    n = jnp.clip(step, 0, cum[-1])  # Traced steps hold the final value.
    # searchsorted(left) gives the first c with cum[c + 1] >= n.
    c = jnp.minimum(jnp.searchsorted(cum[1:], n, side="left"), self.num_cycles - 1)
    n_c = (n - cum[c]).astype(jnp.float32)
    as_f32 = lambda xs: jnp.asarray(np.asarray(xs, np.float64), jnp.float32)[c]
    w, length = as_f32(self.warm_up_steps), as_f32(self.cycle_lengths)
    f0, f1, f2 = as_f32(self.f_start), as_f32(self.f_max), as_f32(self.f_min)
    warm = f0 + (f1 - f0) * n_c / jnp.maximum(w, 1.0)
    decay = f2 + (f1 - f2) * (length - n_c) / (length - w)
    return jnp.where(n_c < w, warm, decay)


# Upstream defaults: LambdaLinearScheduler's own defaults (linear warm-up to a
# constant; "infinite" 1e13-step cycle) and the constant schedule.
COSMOS_SCHEDULER_DEFAULT = LambdaLinear(
  warm_up_steps=(1000,), cycle_lengths=(10**13,), f_start=(1e-6,), f_max=(1.0,), f_min=(1.0,)
)
CONSTANT = LambdaLinear(
  warm_up_steps=(0,), cycle_lengths=(10**13,), f_start=(1.0,), f_max=(1.0,), f_min=(1.0,)
)


def lambda_linear_schedule(base_lr: float, schedule: LambdaLinear) -> Schedule:
  """An optax-compatible schedule ``step -> base_lr * schedule.factor(step)``.

  Args:
    base_lr: the learning rate the factor multiplies.
    schedule: the cycle parameters.

  Returns:
    A callable accepting a Python int (returns a float; raises past the end) or
    an integer ``jax.Array`` / tracer such as optax's ``count`` (returns float32;
    holds the final value past the end).
  """
  base_lr = float(base_lr)

  def fn(step):
    f = schedule.factor(step)
    return base_lr * f

  return fn
