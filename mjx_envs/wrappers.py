"""Env wrappers in the brax style: vmap over worlds, episode truncation, auto-reset.

`wrap_for_training(env, episode_length)` composes them as brax does:
`AutoResetWrapper(VmapWrapper(EpisodeWrapper(env)))`. For closed-loop evaluation use the bare env
(or `VmapWrapper` alone) in a dedicated `lax.scan` that stops counting at the first success;
auto-reset would hide when an episode ended.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from mjx_envs.base import MjxEnv, State

# Info keys the episode and auto-reset bookkeeping own; never restored from the first state.
_STEPS, _TRUNCATION = "steps", "truncation"
_FIRST_DATA, _FIRST_OBS, _FIRST_INFO = "first_data", "first_obs", "first_info"
_NOT_RESTORED = frozenset({"rng", _STEPS, _TRUNCATION, _FIRST_DATA, _FIRST_OBS, _FIRST_INFO})


class Wrapper(MjxEnv):
  """Forwards everything to the wrapped env; subclasses override `reset` / `step`."""

  def __init__(self, env: MjxEnv):  # pylint: disable=super-init-not-called
    self.env = env

  @classmethod
  def default_config(cls) -> Any:
    raise NotImplementedError("ask the wrapped env: wrapper.unwrapped.default_config()")

  def reset(self, rng: jax.Array) -> State:
    return self.env.reset(rng)

  def step(self, state: State, action: jax.Array) -> State:
    return self.env.step(state, action)

  @property
  def action_size(self) -> int:
    return self.env.action_size

  @property
  def observation_size(self):
    return self.env.observation_size

  @property
  def unwrapped(self) -> MjxEnv:
    return self.env.unwrapped

  def __getattr__(self, name: str):
    if name == "env":  # not set yet (e.g. during unpickling): avoid infinite recursion
      raise AttributeError(name)
    return getattr(self.env, name)


class VmapWrapper(Wrapper):
  """Batches `reset` and `step` over a leading world axis.

  Args:
    env: the env to batch.
    batch_size: if given, `reset` also accepts a single key and splits it into this many.
  """

  def __init__(self, env: MjxEnv, batch_size: int | None = None):
    super().__init__(env)
    self.batch_size = batch_size

  def reset(self, rng: jax.Array) -> State:
    """Args: rng: [B] keys, or one key when `batch_size` is set. Returns: State with a [B] axis."""
    if self.batch_size is not None and _is_single_key(rng):
      rng = jax.random.split(rng, self.batch_size)
    return jax.vmap(self.env.reset)(rng)

  def step(self, state: State, action: jax.Array) -> State:
    """Args: state: batched State; action: [B, action_size]."""
    return jax.vmap(self.env.step)(state, action)


def _is_single_key(rng: jax.Array) -> bool:
  if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key):
    return rng.ndim == 0
  return rng.ndim == 1  # raw uint32[2] key


class EpisodeWrapper(Wrapper):
  """Truncates episodes at `episode_length` control steps and repeats actions.

  Adds `info["steps"]` (float32 count of control steps in this episode) and `info["truncation"]`
  (1.0 when the episode ended only because of the step limit, brax's convention for bootstrapping).

  Args:
    env: an unbatched env.
    episode_length: maximum number of control steps (after action repeat) per episode.
    action_repeat: each `step` applies the action this many times and sums the rewards.
  """

  def __init__(self, env: MjxEnv, episode_length: int, action_repeat: int = 1):
    super().__init__(env)
    if episode_length < 1 or action_repeat < 1:
      raise ValueError(
        f"episode_length and action_repeat must be >= 1, got {episode_length}, {action_repeat}"
      )
    self.episode_length = episode_length
    self.action_repeat = action_repeat

  def reset(self, rng: jax.Array) -> State:
    state = self.env.reset(rng)
    zero = jnp.zeros((), jnp.float32)
    return state.replace(info={**state.info, _STEPS: zero, _TRUNCATION: zero})

  def step(self, state: State, action: jax.Array) -> State:
    def one(s: State, _) -> tuple[State, jax.Array]:
      s = self.env.step(s, action)
      return s, s.reward

    state, rewards = jax.lax.scan(one, state, None, length=self.action_repeat)
    steps = state.info[_STEPS] + self.action_repeat
    at_limit = steps >= self.episode_length
    done = jnp.where(at_limit, jnp.ones_like(state.done), state.done)
    truncation = jnp.where(at_limit, 1.0 - state.done, jnp.zeros_like(state.done))
    return state.replace(
      reward=jnp.sum(rewards, axis=0),
      done=done,
      info={**state.info, _STEPS: steps, _TRUNCATION: truncation},
    )


def _where_done(done: jax.Array, when_done: Any, otherwise: Any) -> Any:
  """Per-world select over matching pytrees; `done` is [B] and broadcasts over trailing axes."""

  def select(x, y):
    mask = jnp.reshape(done, done.shape + (1,) * (x.ndim - done.ndim))
    return jnp.where(mask, x, y)

  return jax.tree.map(select, when_done, otherwise)


class AutoResetWrapper(Wrapper):
  """Resets worlds whose episode ended, inside `step`, so a batch can be stepped forever.

  With `full_reset=False` (default, brax/playground behaviour) a done world gets back the state its
  first `reset` produced: `data`, `obs`, and every env-owned `info` entry (controller state such as
  the gripper accumulator), cached in `info` at reset. Its rng keeps advancing. With
  `full_reset=True` the wrapped env's `reset` runs every step from keys split off `info["rng"]` and
  done worlds take that fresh state (new initial conditions each episode; one reset per step).

  The step counter of `EpisodeWrapper` is zeroed at the start of the step after a done one, as in
  brax, so the returned done state still shows the episode's final count and truncation flag.

  Args:
    env: a batched env (`VmapWrapper` inside).
    full_reset: see above; needs the env to keep a per-world key in `info["rng"]`.
  """

  def __init__(self, env: MjxEnv, full_reset: bool = False):
    super().__init__(env)
    self.full_reset = full_reset

  def reset(self, rng: jax.Array) -> State:
    state = self.env.reset(rng)
    if self.full_reset:
      if "rng" not in state.info:
        raise KeyError("AutoResetWrapper(full_reset=True) needs the env to keep info['rng']")
      return state
    first_info = {k: v for k, v in state.info.items() if k not in _NOT_RESTORED}
    return state.replace(
      info={**state.info, _FIRST_DATA: state.data, _FIRST_OBS: state.obs, _FIRST_INFO: first_info}
    )

  def step(self, state: State, action: jax.Array) -> State:
    info = state.info
    if _STEPS in info:
      info = {**info, _STEPS: jnp.where(state.done > 0, jnp.zeros_like(info[_STEPS]), info[_STEPS])}
    state = state.replace(done=jnp.zeros_like(state.done), info=info)
    state = self.env.step(state, action)
    done = state.done > 0

    if self.full_reset:
      keys = jax.vmap(jax.random.split)(state.info["rng"])  # [B, 2, ...]
      fresh = self.env.reset(keys[:, 1])
      restored = {k: v for k, v in fresh.info.items() if k not in (_STEPS, _TRUNCATION)}
      current = {k: state.info[k] for k in restored}
      info = {**state.info, **_where_done(done, restored, current)}
      return state.replace(
        data=_where_done(done, fresh.data, state.data),
        obs=_where_done(done, fresh.obs, state.obs),
        info=info,
      )

    first_info = state.info[_FIRST_INFO]
    current = {k: state.info[k] for k in first_info}
    info = {**state.info, **_where_done(done, first_info, current)}
    return state.replace(
      data=_where_done(done, state.info[_FIRST_DATA], state.data),
      obs=_where_done(done, state.info[_FIRST_OBS], state.obs),
      info=info,
    )


def wrap_for_training(
  env: MjxEnv, episode_length: int, action_repeat: int = 1, full_reset: bool = False
) -> MjxEnv:
  """`AutoResetWrapper(VmapWrapper(EpisodeWrapper(env, episode_length, action_repeat)))`."""
  env = EpisodeWrapper(env, episode_length, action_repeat)
  env = VmapWrapper(env)
  return AutoResetWrapper(env, full_reset=full_reset)
