"""Vmap, episode truncation and auto-reset, on a tiny analytic env (no physics, exact values)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_envs import base, wrappers


@dataclasses.dataclass(frozen=True)
class CounterConfig:
  ctrl_dt: float = 0.05
  goal: float = 3.0  # done once x reaches this


class CounterEnv(base.MjxEnv):
  """x starts at a key-dependent value in [0, 0.5); each step adds action[0]; done when x >= goal.

  `info["ticks"]` is env-owned controller state (like the gripper accumulator): it counts steps and
  must go back to 0 when a world is reset.
  """

  def __init__(self, **overrides):
    super().__init__(base.override_config(CounterConfig(), overrides))

  @classmethod
  def default_config(cls):
    return CounterConfig()

  @property
  def action_size(self):
    return 1

  def reset(self, rng):
    rng, sub = jax.random.split(rng)
    x = 0.5 * jax.random.uniform(sub)
    zero = jnp.zeros(())
    return base.State(
      data={"x": x}, obs={"x": x[None]}, reward=zero, done=zero, metrics={},
      info={"rng": rng, "ticks": jnp.zeros((), jnp.int32)},
    )

  def step(self, state, action):
    x = state.data["x"] + action[0]
    done = (x >= self._config.goal).astype(jnp.float32)
    return state.replace(
      data={"x": x}, obs={"x": x[None]}, reward=action[0], done=done,
      info={**state.info, "ticks": state.info["ticks"] + 1},
    )


def test_vmap_wrapper_batches_and_splits_a_single_key():
  env = wrappers.VmapWrapper(CounterEnv(), batch_size=4)
  state = env.reset(jax.random.PRNGKey(0))
  assert state.obs["x"].shape == (4, 1)
  assert len(set(np.asarray(state.data["x"]).tolist())) == 4  # different keys per world
  state = env.step(state, jnp.arange(4.0)[:, None])
  np.testing.assert_allclose(state.reward, np.arange(4.0))
  keys = jax.random.split(jax.random.PRNGKey(1), 3)
  assert wrappers.VmapWrapper(CounterEnv()).reset(keys).obs["x"].shape == (3, 1)


def test_episode_wrapper_truncates_and_counts():
  env = wrappers.EpisodeWrapper(CounterEnv(goal=100.0), episode_length=3)
  state = env.reset(jax.random.PRNGKey(0))
  assert float(state.info["steps"]) == 0
  for t in range(1, 4):
    state = env.step(state, jnp.ones(1))
    assert float(state.info["steps"]) == t
    assert float(state.done) == (1.0 if t == 3 else 0.0)
  assert float(state.info["truncation"]) == 1.0  # ended by the limit, not by the task
  # An episode that ends by success at the limit is not a truncation.
  env = wrappers.EpisodeWrapper(CounterEnv(goal=1.0), episode_length=1)
  state = env.step(env.reset(jax.random.PRNGKey(0)), jnp.ones(1))
  assert float(state.done) == 1.0 and float(state.info["truncation"]) == 0.0


def test_episode_wrapper_action_repeat_sums_rewards():
  env = wrappers.EpisodeWrapper(CounterEnv(goal=100.0), episode_length=10, action_repeat=2)
  state = env.reset(jax.random.PRNGKey(0))
  x0 = float(state.data["x"])
  state = env.step(state, jnp.full(1, 0.25))
  assert float(state.reward) == pytest.approx(0.5) and float(state.info["steps"]) == 2
  assert float(state.data["x"]) == pytest.approx(x0 + 0.5)
  assert int(state.info["ticks"]) == 2
  with pytest.raises(ValueError, match="episode_length"):
    wrappers.EpisodeWrapper(CounterEnv(), episode_length=0)


def test_auto_reset_restores_first_state_for_done_worlds_only():
  env = wrappers.wrap_for_training(CounterEnv(goal=2.0), episode_length=100)
  state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
  first_x = np.asarray(state.data["x"])
  step = jax.jit(env.step)
  # World 0 moves fast (done on step 2), world 1 slowly, world 2 not at all.
  action = jnp.array([[1.0], [0.25], [0.0]])
  state = step(state, action)
  np.testing.assert_allclose(state.done, [0, 0, 0])
  state = step(state, action)
  np.testing.assert_allclose(state.done, [1, 0, 0])
  x = np.asarray(state.data["x"])
  # The done world is back at its first state (data, obs and env-owned info); the others are not.
  assert x[0] == pytest.approx(first_x[0])
  np.testing.assert_allclose(state.obs["x"][0], [first_x[0]])
  np.testing.assert_allclose(x[1:], first_x[1:] + 2 * np.array([0.25, 0.0]), rtol=1e-6)
  np.testing.assert_array_equal(state.info["ticks"], [0, 2, 2])
  # The done step still reports the episode's length; the counter restarts on the next step.
  np.testing.assert_array_equal(state.info["steps"], [2, 2, 2])
  state = step(state, action)
  np.testing.assert_array_equal(state.info["steps"], [1, 3, 3])
  np.testing.assert_allclose(state.data["x"][0], first_x[0] + 1.0, rtol=1e-6)
  # The rng keeps its own stream (not restored), so full resets would differ per episode.
  assert "rng" not in state.info["first_info"]


def test_auto_reset_after_truncation_and_full_reset_draws_new_starts():
  env = wrappers.wrap_for_training(CounterEnv(goal=100.0), episode_length=2, full_reset=True)
  state = env.reset(jax.random.split(jax.random.PRNGKey(3), 2))
  first_x = np.asarray(state.data["x"])
  state = env.step(state, jnp.ones((2, 1)))
  state = env.step(state, jnp.ones((2, 1)))
  np.testing.assert_allclose(state.done, [1, 1])
  np.testing.assert_allclose(state.info["truncation"], [1, 1])
  x = np.asarray(state.data["x"])
  assert np.all((x >= 0) & (x < 0.5))  # a reset value ...
  assert not np.allclose(x, first_x)  # ... drawn afresh, not the cached first state
  np.testing.assert_array_equal(state.info["ticks"], [0, 0])


def test_wrappers_forward_properties():
  env = wrappers.wrap_for_training(CounterEnv(), episode_length=5)
  assert env.action_size == 1
  assert env.observation_size == {"x": (1,)}
  assert env.dt == pytest.approx(0.05)
  assert isinstance(env.unwrapped, CounterEnv)
  with pytest.raises(KeyError, match="goal"):
    CounterEnv(gaol=1.0)
