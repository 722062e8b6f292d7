"""ACT's temporal ensembling of overlapping action chunks, batched and jittable.

With temporal ensembling (ACT's ``--temporal_agg``) the model is queried at every step; the
chunk predicted at step s holds actions for steps s .. s + C - 1. The action executed at step t
is the weighted mean of every prediction for t, i.e. of the chunks predicted at steps
max(0, t - C + 1) .. t, ordered oldest first with weights w_i = exp(-k i) (i = 0 the oldest,
k = 0.01 in ACT; ``training_stack.md`` 2.1).

The state is LeRobot's online form (``ACTTemporalEnsembler``): instead of ACT's
[T, T + C, A] table of every past chunk, a window of the C pending steps t .. t + C - 1 keeps a
running weighted sum and the number of predictions received so far. Each update adds the new
chunk with the weight of its arrival index, pops step t, and opens an empty slot for t + C, so
memory is [B, C, A] whatever the episode length. Unlike LeRobot's running mean, the state keeps
the unnormalised sum (the normaliser is the cumulative weight of ``count`` arrivals), which is
the same number with one division instead of one per update.

The open-loop mode (ACT without ``--temporal_agg``) executes ``n_action_steps`` actions of a
chunk, then asks for a new one. ``needs_query`` tells the caller which envs need a prediction
this step, so a batched policy can skip the model with ``lax.cond`` when none does.

Both states are pytrees with B leading; ``update`` / ``reset_where`` / ``needs_query`` take
either.
"""

from __future__ import annotations

from flax import struct
import jax
import jax.numpy as jnp
import numpy as np

ACT_COEFF = 0.01


@struct.dataclass
class EnsembleState:
  """Pending steps t .. t + C - 1 of B envs.

  Attributes:
    weighted_sum: [B, C, A] float32, sum over received predictions of w_i * action.
    count: [B, C] int32, predictions received per pending step (0 = none yet).
    coeff: k of w_i = exp(-k i) (static).
  """

  weighted_sum: jax.Array
  count: jax.Array
  coeff: float = struct.field(pytree_node=False, default=ACT_COEFF)


@struct.dataclass
class OpenLoopState:
  """The chunk being executed open loop.

  Attributes:
    chunk: [B, C, A] float32, the last prediction of each env.
    step: [B] int32, actions of ``chunk`` already executed.
    n_action_steps: actions executed per prediction, 1 .. C (static).
  """

  chunk: jax.Array
  step: jax.Array
  n_action_steps: int = struct.field(pytree_node=False, default=1)


def ensemble_weights(chunk: int, coeff: float = ACT_COEFF) -> np.ndarray:
  """[C] float32 weights exp(-k i) of the i-th oldest prediction (unnormalised)."""
  return np.exp(-float(coeff) * np.arange(chunk, dtype=np.float64)).astype(np.float32)


def init(batch: int, chunk: int, action_dim: int, *, coeff: float = ACT_COEFF) -> EnsembleState:
  """An empty temporal ensembler.

  Args:
    batch: B envs.
    chunk: C, the chunk length of the model.
    action_dim: A.
    coeff: k of the weights (ACT 0.01; 0 is a plain mean, k < 0 favours newer predictions).

  Raises:
    ValueError: a non-positive size or a non-finite coeff.
  """
  _check_sizes(batch, chunk, action_dim)
  if not np.isfinite(coeff):
    raise ValueError(f"ensembling.init: coeff must be finite, got {coeff}")
  return EnsembleState(weighted_sum=jnp.zeros((batch, chunk, action_dim), jnp.float32),
                       count=jnp.zeros((batch, chunk), jnp.int32), coeff=float(coeff))


def init_open_loop(batch: int, chunk: int, action_dim: int, n_action_steps: int) -> OpenLoopState:
  """An open-loop executor whose first ``update`` takes the prediction.

  Args:
    batch, chunk, action_dim: B, C, A.
    n_action_steps: actions executed per prediction, 1 .. C.

  Raises:
    ValueError: a non-positive size or n_action_steps outside [1, C].
  """
  _check_sizes(batch, chunk, action_dim)
  if not 1 <= n_action_steps <= chunk:
    raise ValueError(f"ensembling.init_open_loop: n_action_steps must be in [1, chunk={chunk}], "
                     f"got {n_action_steps}")
  # step == n_action_steps marks "chunk used up", so the first update queries.
  return OpenLoopState(chunk=jnp.zeros((batch, chunk, action_dim), jnp.float32),
                       step=jnp.full((batch,), n_action_steps, jnp.int32),
                       n_action_steps=int(n_action_steps))


def needs_query(state: EnsembleState | OpenLoopState) -> jax.Array:
  """[B] bool: envs whose next ``update`` uses the prediction (always all with ensembling)."""
  if isinstance(state, EnsembleState):
    return jnp.ones(state.count.shape[:1], bool)
  return state.step >= state.n_action_steps


def update(state: EnsembleState | OpenLoopState,
           chunk_pred: jax.Array) -> tuple[EnsembleState | OpenLoopState, jax.Array]:
  """Takes this step's prediction and returns the action to execute.

  Args:
    state: from ``init`` / ``init_open_loop`` / a previous ``update``.
    chunk_pred: [B, C, A] the chunk predicted at this step (actions for t .. t + C - 1). In
      open-loop mode rows with ``needs_query`` False are ignored (pass anything of that shape).

  Returns:
    (state for step t + 1, [B, A] float32 action for step t).

  Raises:
    ValueError: chunk_pred's shape differs from the state's [B, C, A].
  """
  pred = jnp.asarray(chunk_pred, jnp.float32)
  expected = state.weighted_sum.shape if isinstance(state, EnsembleState) else state.chunk.shape
  if pred.shape != expected:
    raise ValueError(f"ensembling.update: chunk_pred has shape {pred.shape}, expected {expected}")
  if isinstance(state, OpenLoopState):
    return _update_open_loop(state, pred)
  chunk = expected[1]
  w = jnp.asarray(ensemble_weights(chunk, state.coeff))
  # cum[n - 1] is the total weight of n predictions; pending steps never exceed C of them.
  cum = jnp.cumsum(w)
  total = state.weighted_sum + pred * w[state.count][..., None]  # [B, C, A]
  count = state.count + 1
  action = total[:, 0] / cum[count[:, 0] - 1][:, None]
  # Pop step t; step t + C has no prediction yet.
  weighted_sum = jnp.concatenate([total[:, 1:], jnp.zeros_like(total[:, :1])], axis=1)
  count = jnp.concatenate([count[:, 1:], jnp.zeros_like(count[:, :1])], axis=1)
  return state.replace(weighted_sum=weighted_sum, count=count), action


def _update_open_loop(state: OpenLoopState, pred: jax.Array) -> tuple[OpenLoopState, jax.Array]:
  query = needs_query(state)
  chunk = jnp.where(query[:, None, None], pred, state.chunk)
  step = jnp.where(query, 0, state.step)
  action = jnp.take_along_axis(chunk, step[:, None, None], axis=1)[:, 0]
  return state.replace(chunk=chunk, step=step + 1), action


def reset_where(state: EnsembleState | OpenLoopState, mask: jax.Array):
  """Forgets the pending predictions of the envs where ``mask`` [B] is True (episode restart)."""
  mask = jnp.asarray(mask, bool)
  if isinstance(state, EnsembleState):
    if mask.shape != state.count.shape[:1]:
      raise ValueError(f"ensembling.reset_where: mask has shape {mask.shape}, expected "
                       f"{state.count.shape[:1]}")
    return state.replace(
      weighted_sum=jnp.where(mask[:, None, None], 0.0, state.weighted_sum),
      count=jnp.where(mask[:, None], 0, state.count))
  if mask.shape != state.step.shape:
    raise ValueError(f"ensembling.reset_where: mask has shape {mask.shape}, expected "
                     f"{state.step.shape}")
  return state.replace(step=jnp.where(mask, state.n_action_steps, state.step))


def _check_sizes(batch: int, chunk: int, action_dim: int) -> None:
  for name, v in (("batch", batch), ("chunk", chunk), ("action_dim", action_dim)):
    if int(v) < 1:
      raise ValueError(f"ensembling: {name} must be >= 1, got {v}")
