"""Closed-loop batched rollouts with LIBERO's evaluation protocol, and the policy interface.

A rollout starts B worlds from B initial-state rows, sends `num_noop` settle actions
`[0, 0, 0, 0, 0, 0, -1]` (success is not checked during them, as in OpenVLA's
`run_libero_eval.py`), then runs the policy for up to `max_steps` control steps. Success is latched
per world at the first step whose state satisfies the task; a finished world is frozen (its state
is no longer replaced, there is no auto-reset), and the loop stops early once every world is done.

One `lax.while_loop` covers both phases (a `lax.cond` on the scalar step counter picks the settle
action or the policy), so the env step is traced and compiled once, not once per phase; MJX step
compiles take about a minute on a 2-core CPU.

Policies are pure functions of a batch:
  * stateless: `policy(obs, key) -> action` with obs a dict of [B, ...] arrays and action [B, 7];
  * stateful: an object with `init(obs, key) -> carry` and `__call__(carry, obs, key) ->
    (carry, action)` (`Policy`). `init` sees the observation after the settle steps.
`as_policy` turns either into a `Policy`; `noop_policy` and `random_policy` are sanity baselines.
"""

from __future__ import annotations

import functools
import importlib
from typing import Any, Callable, Hashable, Protocol, runtime_checkable

from flax import struct
import jax
import jax.numpy as jnp
import numpy as np

from mjx_envs.base import MjxEnv, State

# LIBERO / OpenVLA settle action ("dummy action"): no motion, gripper open.
NOOP_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)
NUM_NOOP_STEPS = 10


@runtime_checkable
class Policy(Protocol):
  """A batched, possibly stateful policy.

  `init(obs, key)` returns the carry for a fresh batch of episodes (any pytree; `()` if none);
  `__call__(carry, obs, key)` returns `(carry, action)` with action [B, action_size] in [-1, 1].
  Both must be traceable (they run inside `jax.jit` / `lax.while_loop`).

  A policy with weights should also have `params` (a pytree of arrays) and `bind(params) ->
  policy` (the same policy on other, possibly traced, arrays): `Rollout` then passes the weights
  to its jitted program as an argument. Arrays a jitted function merely closes over are embedded
  in the program as constants, which for a world model of billions of parameters makes compiling
  slow, memory-hungry, and can exceed the 2 GB program limit.
  """

  def init(self, obs: dict[str, jax.Array], key: jax.Array) -> Any:
    ...

  def __call__(
    self, carry: Any, obs: dict[str, jax.Array], key: jax.Array
  ) -> tuple[Any, jax.Array]:
    ...


class StatelessPolicy:
  """Wraps `fn(obs, key) -> action` as a `Policy` with an empty carry."""

  def __init__(self, fn: Callable[[dict[str, jax.Array], jax.Array], jax.Array]):
    self.fn = fn

  def init(self, obs: dict[str, jax.Array], key: jax.Array) -> tuple:
    del obs, key
    return ()

  def __call__(self, carry: tuple, obs: dict[str, jax.Array], key: jax.Array):
    return carry, self.fn(obs, key)


def as_policy(policy: Any) -> Policy:
  """Returns `policy` if it has `init` and is callable, else wraps a plain `fn(obs, key)`.

  Raises:
    TypeError: `policy` is neither.
  """
  if callable(policy) and callable(getattr(policy, "init", None)):
    return policy
  if callable(policy):
    return StatelessPolicy(policy)
  raise TypeError(f"a policy must be callable (obs, key) -> action or have init/__call__, "
                  f"got {type(policy).__name__}")


def _batch_size(obs: dict[str, jax.Array]) -> int:
  return jax.tree.leaves(obs)[0].shape[0]


def noop_policy(action_size: int = 7) -> Callable[[dict[str, jax.Array], jax.Array], jax.Array]:
  """A stateless policy that always sends the settle action (arm still, gripper open)."""
  noop = np.zeros(action_size, np.float32)
  noop[-1] = -1.0

  def policy(obs, key):
    del key
    return jnp.broadcast_to(jnp.asarray(noop), (_batch_size(obs), action_size))

  return policy


def random_policy(action_size: int = 7) -> Callable[[dict[str, jax.Array], jax.Array], jax.Array]:
  """A stateless policy with actions uniform in [-1, 1]^action_size, independent per world."""

  def policy(obs, key):
    return jax.random.uniform(key, (_batch_size(obs), action_size), jnp.float32, -1.0, 1.0)

  return policy


BUILTIN_POLICIES = ("expert", "noop", "random")


def policy_factory(name: str) -> Callable[[MjxEnv], Any]:
  """`factory(env) -> policy` for a policy name.

  Factories with `factory.task_agnostic = True` build policies that depend on the env only
  through its scene, goal and config (not its language or initial states), so tasks with the
  same structure may share one policy and one compiled rollout (`shared_rollout`). The built-in
  ones are; a custom factory may set the attribute itself.

  Args:
    name: "expert" (`mjx_envs.experts.make_expert`, privileged state), "noop" (settle action
      forever), "random" (uniform actions), or "package.module:function" naming any
      `function(env) -> policy` (how learned policies plug in).

  Raises:
    ValueError: unknown name. ImportError: the module (or mjx_envs.experts) cannot be imported.
  """
  if name == "noop":
    factory = lambda env: noop_policy(env.action_size)  # noqa: E731
  elif name == "random":
    factory = lambda env: random_policy(env.action_size)  # noqa: E731
  elif name == "expert":

    def factory(env):
      try:
        from mjx_envs import experts  # pylint: disable=import-outside-toplevel
      except ImportError as e:
        raise ImportError("--policy expert needs mjx_envs.experts (make_expert(env)), which "
                          f"could not be imported: {e}") from e
      return experts.make_expert(env)

  elif ":" in name:
    module, attr = name.split(":", 1)
    fn = getattr(importlib.import_module(module), attr, None)
    if not callable(fn):
      raise ValueError(f"policy {name!r}: {module} has no callable {attr!r}")
    return fn
  else:
    raise ValueError(f"unknown policy {name!r}: use one of {BUILTIN_POLICIES} or "
                     "'package.module:function' (function(env) -> policy)")
  factory.task_agnostic = True
  return factory


def structure_key(env: MjxEnv) -> Hashable | None:
  """Equal keys = envs whose rollouts are the same program: one compiled model object, the same
  goal predicates and config (e.g. all LIBERO-Spatial tasks). None for envs without a
  `scene` / `problem` (never shared)."""
  base = env.unwrapped
  scene, problem = getattr(base, "scene", None), getattr(base, "problem", None)
  if scene is None or problem is None:
    return None
  goal = tuple((p.name, tuple(p.args)) for p in problem.goal)
  return (type(base), id(scene.mj_model), goal, base.config)


class PolicyPool:
  """One policy per env structure for a task-agnostic factory, else one per call.

  Args:
    factory: `factory(env) -> policy` (see `policy_factory`).
  """

  def __init__(self, factory: Callable[[MjxEnv], Any]):
    self.factory = factory
    self.shared = bool(getattr(factory, "task_agnostic", False))
    self._policies: dict[Hashable, Any] = {}

  def __call__(self, env: MjxEnv) -> Any:
    key = structure_key(env) if self.shared else None
    if key is None:
      return self.factory(env)
    if key not in self._policies:
      self._policies[key] = self.factory(env)
    return self._policies[key]


def shared_rollout(cache: dict | None, env: MjxEnv, policy: Any, settings: tuple,
                   build: Callable[[], Any]) -> Any:
  """`build()` once per (env structure, policy object, settings) when `cache` is a dict.

  The cached value (typically a `Rollout` built on the first env of a structure) serves every
  later env with the same `structure_key`, so e.g. the ten LIBERO-Spatial tasks compile once.
  Pass the task's own initial-state rows to it.
  """
  key = structure_key(env)
  if cache is None or key is None:
    return build()
  full = (key, id(policy), settings)
  if full not in cache:
    cache[full] = (policy, build())  # holding the policy keeps its id from being reused
  return cache[full][1]


@struct.dataclass
class RolloutResult:
  """What a batched rollout returns (B worlds).

  Attributes:
    success: [B] bool, latched at the first successful policy step.
    steps: [B] int32 policy steps taken: the step of first success (1-based), else the number of
      policy steps the loop ran (= `max_steps` unless every world finished earlier).
    num_policy_steps: [] int32 policy steps the loop ran (early exit when all worlds are done).
    records: pytree of [max_steps, B, ...] arrays from `record(state, action)` at each policy
      step (the state *before* the action), or None. Entries at index >= `steps[b]` are not
      meaningful for world b.
    final_state: the batched State after the last step; a successful world stays at the state in
      which success was first seen.
    final_carry: the policy's carry after the last step (e.g. what it imagined).
  """

  success: jax.Array
  steps: jax.Array
  num_policy_steps: jax.Array
  records: Any
  final_state: State
  final_carry: Any = None


def success_of(state: State) -> jax.Array:
  """[B] bool task success of a batched state: `info["success"]`, else `done > 0`."""
  if "success" in state.info:
    return state.info["success"].astype(bool)
  return state.done > 0


def _tree_where(mask: jax.Array, x: Any, y: Any) -> Any:
  """Per-world select: `mask` [B] broadcasts over each leaf's trailing axes."""

  def pick(a, b):
    return jnp.where(jnp.reshape(mask, mask.shape + (1,) * (a.ndim - mask.ndim)), a, b)

  return jax.tree.map(pick, x, y)


def reset_batch(env: MjxEnv, rows: jax.Array, init_index: jax.Array, key: jax.Array) -> State:
  """Batched reset from init-state rows.

  Args:
    env: an unbatched env with `reset_to_state(row, rng)` (e.g. `LiberoTaskEnv`).
    rows: [B, state_size] float init-state rows.
    init_index: [B] int32 row indices, stored in `info["init_index"]` for bookkeeping.
    key: PRNG key, split per world.

  Returns:
    A State with a leading [B] axis.
  """
  if not hasattr(env, "reset_to_state"):
    raise TypeError(f"{type(env).__name__} has no reset_to_state(row, rng); evaluation needs it")
  keys = jax.random.split(key, rows.shape[0])
  state = jax.vmap(env.reset_to_state)(rows, keys)
  return state.replace(info={**state.info, "init_index": jnp.asarray(init_index, jnp.int32)})


class Rollout:
  """Batched rollouts of one env and policy: `rollout(rows, init_index, key) -> RolloutResult`.

  `reset` and `run` are separate jitted programs so that one reset compile serves every rollout
  of the same env and batch size (evaluation, collection and benchmarks share it through XLA's
  compilation cache), and benchmarks can time `run` alone. Each new batch size recompiles both:
  keep B fixed (pad).

  Args:
    env: unbatched env with `reset_to_state` and `step`.
    policy: a `Policy` or a stateless `fn(obs, key) -> action` (see `as_policy`).
    max_steps: policy steps per episode (LIBERO-Spatial 220, -Object 280, Goal 300, Long 520).
    num_noop: settle steps before the policy (OpenVLA: 10); not checked for success.
    noop_action: the settle action, [action_size].
    record: optional `record(state, action) -> pytree` of the batched pre-step state and the
      action taken; its outputs are stacked into `RolloutResult.records` ([max_steps, B, ...]).

  Raises:
    ValueError: non-positive `max_steps`, negative `num_noop`, or a bad `noop_action` width.
  """

  def __init__(
    self,
    env: MjxEnv,
    policy: Any,
    *,
    max_steps: int,
    num_noop: int = NUM_NOOP_STEPS,
    noop_action: tuple[float, ...] = NOOP_ACTION,
    record: Callable[[State, jax.Array], Any] | None = None,
  ):
    if max_steps < 1 or num_noop < 0:
      raise ValueError(f"need max_steps >= 1 and num_noop >= 0, got {max_steps}, {num_noop}")
    if len(noop_action) != env.action_size:
      raise ValueError(f"noop_action has {len(noop_action)} entries, env.action_size is "
                       f"{env.action_size}")
    self.env, self.policy = env, as_policy(policy)
    self.max_steps, self.num_noop = int(max_steps), int(num_noop)
    self._noop = np.asarray(noop_action, np.float32)
    self._record = record
    self.reset = jax.jit(functools.partial(reset_batch, env))
    # Weights of a policy with `params` / `bind` go in as an argument, not as constants.
    self._params = getattr(self.policy, "params", None) if hasattr(self.policy, "bind") else None
    self._run = jax.jit(self.loop)

  def run(self, state: State, key: jax.Array) -> RolloutResult:
    """The compiled settle + policy loop from a batched reset state."""
    return self._run(state, key, self._params)

  def __call__(self, rows: jax.Array, init_index: jax.Array, key: jax.Array) -> RolloutResult:
    """Resets B worlds to `rows` [B, state_size] (`init_index` [B] int32) and rolls them out."""
    reset_key, run_key = jax.random.split(key)
    rows = jnp.asarray(rows, jnp.float32)
    return self.run(self.reset(rows, jnp.asarray(init_index, jnp.int32), reset_key), run_key)

  def loop(self, state: State, key: jax.Array, params: Any = None) -> RolloutResult:
    """The settle + policy loop from a batched reset state (traceable; `run` is its jit).

    Args:
      state: batched reset state.
      key: PRNG key.
      params: the policy's weights for `policy.bind` (None: the policy as given).
    """
    policy = self.policy if params is None else self.policy.bind(params)
    env, record, num_noop = self.env, self._record, self.num_noop
    max_steps, total = self.max_steps, self.num_noop + self.max_steps
    b, a = state.reward.shape[0], env.action_size
    init_key, policy_key = jax.random.split(key)
    # Placeholders of the right structure; the real carry is made at the first policy step.
    carry = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype),
                         jax.eval_shape(policy.init, state.obs, init_key))
    records = None
    if record is not None:
      shapes = jax.eval_shape(record, state, jnp.zeros((b, a), jnp.float32))
      records = jax.tree.map(lambda s: jnp.zeros((max_steps,) + s.shape, s.dtype), shapes)
    vstep = jax.vmap(env.step)
    noop = jnp.broadcast_to(jnp.asarray(self._noop), (b, a))

    def cond(c):
      i, _, _, done, _, _ = c
      return (i < total) & ~jnp.all(done)

    def body(c):
      i, state, carry, done, steps, records = c
      t = i - num_noop  # policy step index; negative while settling
      carry = jax.lax.cond(t == 0, lambda: policy.init(state.obs, init_key), lambda: carry)

      def act(carry):
        new_carry, action = policy(carry, state.obs, jax.random.fold_in(policy_key, t))
        return new_carry, jnp.asarray(action, jnp.float32).reshape(b, a)

      carry, action = jax.lax.cond(t < 0, lambda c: (c, noop), act, carry)
      if records is not None:
        # While settling this writes slot 0, which the first policy step then overwrites.
        rec = record(state, action)
        records = jax.tree.map(lambda buf, x: buf.at[jnp.maximum(t, 0)].set(x), records, rec)
      nxt = vstep(state, action)
      hit = success_of(nxt) & (t >= 0) & ~done
      state = _tree_where(done, state, nxt)  # finished worlds stay frozen
      steps = jnp.where(done | (t < 0), steps, t + 1)
      return i + 1, state, carry, done | hit, steps, records

    init = (jnp.int32(0), state, carry, jnp.zeros(b, bool), jnp.zeros(b, jnp.int32), records)
    i, state, carry, done, steps, records = jax.lax.while_loop(cond, body, init)
    return RolloutResult(success=done, steps=steps, num_policy_steps=jnp.maximum(i - num_noop, 0),
                         records=records, final_state=state, final_carry=carry)


def make_rollout(env: MjxEnv, policy: Any, **kwargs: Any) -> Rollout:
  """`Rollout(env, policy, **kwargs)` (kept as the functional spelling)."""
  return Rollout(env, policy, **kwargs)


__all__ = [
  "BUILTIN_POLICIES",
  "NOOP_ACTION",
  "NUM_NOOP_STEPS",
  "Policy",
  "PolicyPool",
  "Rollout",
  "RolloutResult",
  "StatelessPolicy",
  "as_policy",
  "make_rollout",
  "noop_policy",
  "policy_factory",
  "random_policy",
  "reset_batch",
  "shared_rollout",
  "structure_key",
  "success_of",
]
