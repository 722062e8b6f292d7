"""Cosmos's "power" EMA of the parameters (EDM2 sigma_rel parameterisation).

Upstream (``cosmos_dit.md`` section 11.4, ``ema_beta`` + ``FastEmaModelUpdater``):

  gamma   = largest real root of g^3 + 7 g^2 + (16 - s^-2) g + (12 - s^-2) = 0,
            s = rate = 0.1  ->  gamma ~= 6.937204
  it      = iteration + iteration_shift
  beta    = 0                                  if it < 1
          = (1 - 1 / (it + 1)) ** (gamma + 1)  otherwise
  ema     = beta * ema + (1 - beta) * param    over all parameters, in fp32.

**Which iteration.** Upstream's trainer loop runs, for trainer ``iteration = k``
(the number of optimizer steps completed before this one; 0 on a fresh run):
optimizer.step(), scheduler.step(), then ``on_before_zero_grad(..., iteration=k)``
which updates the EMA with ``beta(k)``, and only then ``iteration += 1`` (the
checkpoint of that step is saved as iteration k + 1). So the EMA update that
follows the k-th optimizer step (0-based) uses ``beta(k)`` and sees the params
*after* that step. In a JAX train step that is the optax update count *before*
the update (``count`` in the injected-hyperparams state, equal to the lr
schedule's step), or equivalently ``checkpoint_step - 1``. The very first update
(k = 0) has beta = 0 and copies the params.

The update is a plain ``jax.tree.map`` of elementwise ops, so under ``jit`` each
EMA leaf keeps its parameter's sharding, and it works on any pytree, including
``nnx.State``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def ema_gamma(rate: float) -> float:
  """The power-EMA exponent gamma for a relative std ``rate`` (EDM2's sigma_rel).

  Args:
    rate: sigma_rel, 0.1 upstream.

  Returns:
    The largest real root of ``g^3 + 7 g^2 + (16 - rate^-2) g + (12 - rate^-2)``.

  Raises:
    ValueError: ``rate`` is not positive, or gives no root above -1 (the
      profile would not be normalisable).
  """
  if not rate > 0:
    raise ValueError(f"power EMA rate (sigma_rel) must be positive, got {rate!r}")
  inv = float(rate) ** -2
  roots = np.roots([1.0, 7.0, 16.0 - inv, 12.0 - inv])
  real = roots[np.abs(roots.imag) < 1e-9].real
  gamma = float(real.max())
  if gamma <= -1:
    raise ValueError(f"power EMA rate {rate}: largest real root {gamma} <= -1; use a smaller rate")
  return gamma


@dataclasses.dataclass(frozen=True)
class EMAConfig:
  """Power-EMA settings, as upstream ``EMAConfig``.

  Attributes:
    enabled: whether the train loop keeps an EMA.
    rate: sigma_rel; 0.1 gives gamma ~= 6.937.
    iteration_shift: added to the iteration before computing beta.
  """

  enabled: bool = True
  rate: float = 0.1
  iteration_shift: int = 0

  @property
  def gamma(self) -> float:
    return ema_gamma(self.rate)


def ema_decay(iteration: Any, gamma: float, iteration_shift: int = 0) -> tuple[Any, Any]:
  """``(beta, 1 - beta)`` for an iteration, the second without cancellation.

  ``beta = exp(e)`` and ``1 - beta = -expm1(e)`` with
  ``e = (gamma + 1) * log1p(-1 / (it + 1))``, so ``1 - beta`` (~8e-6 at 1e6
  steps) keeps full fp32 precision rather than being a difference of two
  numbers near 1.

  Args:
    iteration: trainer iteration (see module docstring), a Python int or an
      integer array / tracer of any shape.
    gamma: the exponent from ``ema_gamma``.
    iteration_shift: added to ``iteration``.

  Returns:
    Python floats for a host int, else float32 arrays of ``iteration``'s shape.
  """
  if isinstance(iteration, (int, np.integer)) and not isinstance(iteration, bool):
    it = int(iteration) + iteration_shift
    if it < 1:
      return 0.0, 1.0
    e = (gamma + 1.0) * np.log1p(-1.0 / (it + 1.0))
    return float(np.exp(e)), float(-np.expm1(e))
  it = jnp.asarray(iteration).astype(jnp.float32) + iteration_shift
  # Clamped so it < 1 never evaluates log1p(-1) = -inf (the value is masked anyway).
  e = (gamma + 1.0) * jnp.log1p(-1.0 / (jnp.maximum(it, 1.0) + 1.0))
  beta = jnp.where(it < 1, 0.0, jnp.exp(e))
  return beta, jnp.where(it < 1, 1.0, -jnp.expm1(e))


def ema_beta(iteration: Any, gamma: float, iteration_shift: int = 0) -> Any:
  """``beta(it)``: 0 for ``it < 1``, else ``(1 - 1/(it + 1))^(gamma + 1)``."""
  return ema_decay(iteration, gamma, iteration_shift)[0]


def _check_float(path, x, what: str) -> None:
  if not jnp.issubdtype(jnp.result_type(x), jnp.floating):
    raise TypeError(
      f"power EMA: {what} leaf {jax.tree_util.keystr(path)} has dtype {jnp.result_type(x)}; "
      "only floating-point parameters can be averaged (filter the tree to nnx.Param)"
    )


def init_ema(params: Any) -> Any:
  """An fp32 copy of ``params`` (same structure; each leaf keeps its sharding).

  Args:
    params: pytree of floating arrays, e.g. ``nnx.State`` of ``nnx.Param``.

  Returns:
    The EMA tree, every leaf float32.

  Raises:
    TypeError: a leaf is not floating point (message names the key path).
  """

  def one(path, p):
    _check_float(path, p, "param")
    # astype keeps the sharding; copy so a donated params buffer is not aliased.
    return jnp.array(p, dtype=jnp.float32, copy=True)

  return jax.tree_util.tree_map_with_path(one, params)


def update_ema(
  ema: Any, params: Any, iteration: Any, gamma: float, iteration_shift: int = 0
) -> Any:
  """``ema <- beta(it) * ema + (1 - beta(it)) * params``, computed and kept in fp32.

  Args:
    ema: float32 tree from ``init_ema`` (or a previous update).
    params: same structure, any floating dtype (bf16 params are upcast).
    iteration: the 0-based index of the optimizer step just applied (the optax
      count before that update; see the module docstring).
    gamma: the exponent from ``ema_gamma``.
    iteration_shift: added to ``iteration``.

  Returns:
    The new float32 EMA tree. Jittable; leaves keep their shardings.

  Raises:
    TypeError: an EMA leaf is not float32 or a param leaf is not floating.
    ValueError: the trees' structures differ.
  """
  beta, one_minus = ema_decay(iteration, gamma, iteration_shift)
  if jax.tree.structure(ema) != jax.tree.structure(params):
    raise ValueError(
      "power EMA: ema and params trees differ:\n"
      f"  ema:    {jax.tree.structure(ema)}\n  params: {jax.tree.structure(params)}"
    )

  def one(path, e, p):
    if jnp.result_type(e) != jnp.float32:
      raise TypeError(
        f"power EMA: ema leaf {jax.tree_util.keystr(path)} is {jnp.result_type(e)}, "
        "expected float32"
      )
    _check_float(path, p, "param")
    return beta * e + one_minus * p.astype(jnp.float32)

  return jax.tree_util.tree_map_with_path(one, ema, params)
