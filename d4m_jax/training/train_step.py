"""One sharded optimisation step: loss, gradients, AdamW, power EMA; and its jit signature.

``make_train_step`` turns any ``loss_fn(params, batch, rng) -> (loss, metrics)`` into a pure
``step(state, batch, rng) -> (state, metrics)``. ``jit_train_step`` compiles it with explicit
in/out shardings (state per ``train_state.state_shardings``, batch split over the data axes,
rng and metrics replicated) and donates the state, so parameters and optimizer moments are
updated in place; the logical-axis rules are made ambient while tracing so activation
constraints and context-parallel attention see the mesh.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from d4m_jax import sharding as shd
from d4m_jax.training import ema as ema_lib
from d4m_jax.training import optimizer as optim_lib
from d4m_jax.training.train_state import TrainState

LossFn = Callable[[Any, Mapping[str, jax.Array], jax.Array], tuple[jax.Array, dict]]


def global_norm(tree) -> jax.Array:
  """fp32 L2 norm of a pytree (a cheap finiteness certificate for the saved state)."""
  leaves = jax.tree.leaves(tree)
  return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in leaves))


def apply_update(
  optimizer: optax.GradientTransformation,
  grads,
  opt_state,
  params,
  ema=None,
  step: jax.Array | None = None,
  ema_gamma: float | None = None,
):
  """One optimizer update and, when ``ema`` is given, the power-EMA update after it.

  Shared by the world-model step and both networks of the distillation step.

  Returns:
    ``(params, opt_state, ema)``; ``ema`` is None when none was given.
  """
  updates, opt_state = optimizer.update(grads, opt_state, params)
  params = optax.apply_updates(params, updates)
  if ema is not None:
    # Upstream updates the EMA after the optimizer step with the pre-increment iteration.
    ema = ema_lib.update_ema(ema, params, step, ema_gamma)
  return params, opt_state, ema


def make_train_step(
  loss_fn: LossFn,
  optimizer: optax.GradientTransformation,
  ema_gamma: float | None,
) -> Callable[[TrainState, Mapping[str, jax.Array], jax.Array], tuple[TrainState, dict]]:
  """Builds the pure train step.

  Args:
    loss_fn: ``(params, batch, rng) -> (loss, metrics)``, differentiated w.r.t. params.
    optimizer: from ``optimizer.make_optimizer`` (its state carries lr and grad norm).
    ema_gamma: power-EMA exponent (``ema.ema_gamma(0.1)``), or None without EMA.

  Returns:
    ``step(state, batch, rng) -> (new_state, metrics)``; the per-step key is
    ``fold_in(rng, state.step)``, so a resumed run draws the same noise as an uninterrupted one.
  """

  def step(state: TrainState, batch, rng):
    step_rng = jax.random.fold_in(rng, state.step)
    with jax.named_scope("loss_and_grad"):
      (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        state.params, batch, step_rng
      )
    with jax.named_scope("optimizer"):
      params, opt_state, ema = apply_update(optimizer, grads, state.opt_state, state.params,
                                            state.ema, state.step, ema_gamma)
    metrics = dict(metrics)
    metrics["train/loss"] = loss
    metrics.update(optim_lib.optimizer_metrics(opt_state))
    metrics["train/param_norm"] = global_norm(params)
    new_state = TrainState(step=state.step + 1, params=params, opt_state=opt_state, ema=ema)
    return new_state, metrics

  return step


def batch_sharding(batch_logical: Mapping[str, tuple], mesh: Mesh, rules: shd.Rules, shapes):
  """``NamedSharding`` per batch entry from logical axes, e.g. latent: (BATCH, TIME)."""
  return {
    k: shd.named_sharding(batch_logical.get(k, (shd.BATCH,)), mesh, rules, shapes[k])
    for k in shapes
  }


def jit_train_step(
  step_fn,
  state_shardings: TrainState,
  batch_shardings: Mapping[str, NamedSharding],
  mesh: Mesh,
  rules: shd.Rules,
):
  """``jax.jit`` of ``step_fn`` with explicit shardings and the state donated.

  Returns:
    A compiled-on-first-call function ``(state, batch, rng) -> (state, metrics)``. Callers must
    drop their reference to the donated input state.
  """
  replicated = NamedSharding(mesh, PartitionSpec())

  @functools.wraps(step_fn)
  def with_rules(state, batch, rng):
    with shd.use_mesh(mesh, rules):
      return step_fn(state, batch, rng)

  return jax.jit(
    with_rules,
    in_shardings=(state_shardings, dict(batch_shardings), replicated),
    out_shardings=(state_shardings, replicated),
    donate_argnums=(0,),
  )
