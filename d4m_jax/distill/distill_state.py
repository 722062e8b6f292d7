"""The distillation state: generator, its optimizer and EMA, discriminator heads and theirs.

The generator (student) starts as a copy of the teacher; the frozen teacher itself is *not* in
the state: it is a separate, read-only input of the step (never donated, never updated), which
is what makes "only the heads train" structural rather than a convention. Shardings come from
the DiT's logical axis names exactly as for world-model training (``train_state``); the heads
are small and replicated.
"""

from __future__ import annotations

from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import optax
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from d4m_jax import sharding as shd
from d4m_jax.training import ema as ema_lib
from d4m_jax.training import train_state as ts_lib


@flax.struct.dataclass
class DistillState:
  """Everything a distillation step reads and writes.

  Attributes:
    step: int32 scalar, steps completed.
    g_params: fp32 generator parameters (``nnx.State`` of ``nnx.Param``, the DiT's tree).
    g_opt_state: optax state of ``g_params``.
    g_ema: fp32 power-EMA of ``g_params``, or None.
    d_params: discriminator-head parameters (``nnx.State``).
    d_opt_state: optax state of ``d_params``.
  """

  step: jax.Array
  g_params: Any
  g_opt_state: Any
  g_ema: Any
  d_params: Any
  d_opt_state: Any


def make_init_fn(
  heads_fn: Callable[[nnx.Rngs], nnx.Module],
  g_optimizer: optax.GradientTransformation,
  d_optimizer: optax.GradientTransformation,
  use_ema: bool,
) -> Callable[[jax.Array, Any], DistillState]:
  """A pure ``(rng, teacher_params) -> DistillState`` for ``jax.jit`` / ``jax.eval_shape``."""

  def init(rng: jax.Array, teacher_params) -> DistillState:
    g_params = jax.tree.map(lambda x: jnp.array(x, jnp.float32, copy=True), teacher_params)
    d_params = nnx.state(heads_fn(nnx.Rngs(rng)), nnx.Param)
    return DistillState(
      step=jnp.zeros([], jnp.int32),
      g_params=g_params,
      g_opt_state=g_optimizer.init(g_params),
      g_ema=ema_lib.init_ema(g_params) if use_ema else None,
      d_params=d_params,
      d_opt_state=d_optimizer.init(d_params),
    )

  return init


def state_shardings(
  abstract: DistillState,
  g_optimizer: optax.GradientTransformation,
  d_optimizer: optax.GradientTransformation,
  mesh: Mesh,
  rules: shd.Rules,
) -> DistillState:
  """``NamedSharding`` per leaf: generator trees by the DiT's logical names, heads replicated."""
  g = ts_lib.state_shardings(
    ts_lib.TrainState(abstract.step, abstract.g_params, abstract.g_opt_state, abstract.g_ema),
    g_optimizer, mesh, rules,
  )
  d = ts_lib.state_shardings(
    ts_lib.TrainState(abstract.step, abstract.d_params, abstract.d_opt_state, None),
    d_optimizer, mesh, rules,
  )
  return DistillState(
    step=NamedSharding(mesh, PartitionSpec()),
    g_params=g.params,
    g_opt_state=g.opt_state,
    g_ema=g.ema,
    d_params=d.params,
    d_opt_state=d.opt_state,
  )


def create_distill_state(
  init_fn: Callable[[jax.Array, Any], DistillState],
  teacher_params,
  teacher_shardings,
  g_optimizer: optax.GradientTransformation,
  d_optimizer: optax.GradientTransformation,
  rng: jax.Array,
  mesh: Mesh,
  rules: shd.Rules,
) -> tuple[DistillState, DistillState, DistillState]:
  """Initialises the state straight into its shardings from (sharded) teacher parameters.

  Args:
    init_fn: from ``make_init_fn``.
    teacher_params: the frozen teacher (an ``nnx.State`` of ``nnx.Param``, arrays).
    teacher_shardings: their ``NamedSharding`` tree (e.g. ``teacher_sharding``).
    g_optimizer, d_optimizer: the two optax transformations inside ``init_fn``.
    rng: heads' initialisation key.
    mesh, rules: device mesh and logical rules.

  Returns:
    ``(state, shardings, abstract_state)``; the abstract state (with ``.sharding``) is the
    checkpoint restore target.
  """
  shardings, abstract = abstract_distill_state(init_fn, teacher_params, g_optimizer,
                                               d_optimizer, rng, mesh, rules)
  with shd.use_mesh(mesh, rules):
    state = jax.jit(init_fn, in_shardings=(NamedSharding(mesh, PartitionSpec()),
                                           teacher_shardings),
                    out_shardings=shardings)(rng, teacher_params)
  return state, shardings, abstract


def abstract_distill_state(init_fn, teacher_params, g_optimizer, d_optimizer, rng, mesh: Mesh,
                           rules: shd.Rules) -> tuple[DistillState, DistillState]:
  """``(shardings, abstract_state)`` of ``create_distill_state`` without initialising: what
  restoring a checkpoint needs (no second copy of the generator and its moments in memory)."""
  abstract = jax.eval_shape(init_fn, rng, teacher_params)
  shardings = state_shardings(abstract, g_optimizer, d_optimizer, mesh, rules)
  abstract = jax.tree.map(
    lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shardings
  )
  return shardings, abstract


def teacher_sharding(abstract_params, mesh: Mesh, rules: shd.Rules):
  """``NamedSharding`` tree of DiT parameters (abstract, with logical-axis metadata)."""
  return shd.tree_shardings(abstract_params, nnx.get_partition_spec(abstract_params), mesh, rules)
