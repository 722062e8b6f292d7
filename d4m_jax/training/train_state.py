"""The train state of the world model and its shardings, derived once from an abstract trace.

``TrainState`` is a plain pytree (step, fp32 params, optimizer state, fp32 power EMA). Its
shardings come from the logical axis names the DiT attaches to every parameter, mapped through
the experiment's rules onto the mesh; the optimizer moments and the EMA follow their parameter,
scalars are replicated. The state is *created* directly in that layout by a jitted initialiser,
so a 14B model never exists unsharded on one device.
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


@flax.struct.dataclass
class TrainState:
  """Everything a training step reads and writes.

  Attributes:
    step: int32 scalar, optimizer steps completed.
    params: fp32 master parameters (``nnx.State`` of ``nnx.Param``).
    opt_state: optax state of ``params``.
    ema: fp32 power-EMA copy of ``params``, or None when EMA is off.
  """

  step: jax.Array
  params: Any
  opt_state: Any
  ema: Any


def make_init_fn(
  model_fn: Callable[[nnx.Rngs], nnx.Module], optimizer: optax.GradientTransformation, use_ema: bool
) -> Callable[[jax.Array], TrainState]:
  """A pure ``rng -> TrainState`` initialiser for ``jax.jit`` / ``jax.eval_shape``."""

  def init(rng: jax.Array) -> TrainState:
    params = nnx.state(model_fn(nnx.Rngs(rng)), nnx.Param)
    return TrainState(
      step=jnp.zeros([], jnp.int32),
      params=params,
      opt_state=optimizer.init(params),
      ema=ema_lib.init_ema(params) if use_ema else None,
    )

  return init


def state_shardings(
  abstract_state: TrainState,
  optimizer: optax.GradientTransformation,
  mesh: Mesh,
  rules: shd.Rules,
) -> TrainState:
  """``NamedSharding`` for every leaf of ``abstract_state``.

  Parameters use their logical names (``nnx.get_partition_spec``) through ``rules``; every copy
  of the parameter tree inside the optimizer state and the EMA uses the parameter's sharding;
  everything else (counts, scalars, step) is replicated.
  """
  logical = nnx.get_partition_spec(abstract_state.params)
  params = shd.tree_shardings(abstract_state.params, logical, mesh, rules)
  replicated = NamedSharding(mesh, PartitionSpec())
  opt = optax.tree_map_params(
    optimizer,
    lambda _, s: s,
    abstract_state.opt_state,
    params,
    transform_non_params=lambda _: replicated,
  )
  return TrainState(
    step=replicated,
    params=params,
    opt_state=opt,
    ema=None if abstract_state.ema is None else params,
  )


def create_train_state(
  init_fn: Callable[[jax.Array], TrainState],
  optimizer: optax.GradientTransformation,
  rng: jax.Array,
  mesh: Mesh,
  rules: shd.Rules,
) -> tuple[TrainState, TrainState, TrainState]:
  """Initialises a state straight into its shardings.

  Returns:
    ``(state, shardings, abstract_state)``; the abstract state (``ShapeDtypeStruct`` leaves with
    ``.sharding`` set) is the restore target for checkpoints.
  """
  shardings, abstract = abstract_train_state(init_fn, optimizer, rng, mesh, rules)
  with shd.use_mesh(mesh, rules):
    state = jax.jit(init_fn, out_shardings=shardings)(rng)
  return state, shardings, abstract


def abstract_train_state(
  init_fn: Callable[[jax.Array], TrainState],
  optimizer: optax.GradientTransformation,
  rng: jax.Array,
  mesh: Mesh,
  rules: shd.Rules,
) -> tuple[TrainState, TrainState]:
  """``(shardings, abstract_state)`` without initialising (nothing compiled or allocated): what
  restoring a checkpoint needs."""
  abstract = jax.eval_shape(init_fn, rng)
  shardings = state_shardings(abstract, optimizer, mesh, rules)
  abstract = jax.tree.map(
    lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shardings
  )
  return shardings, abstract
