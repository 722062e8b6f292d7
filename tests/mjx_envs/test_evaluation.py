"""The evaluation protocol on an analytic env (exact step counts), plus the result formats.

`WindowEnv` is a 1-D world: x starts at row[0], each step adds action[0], success holds while
x is in [row[1], row[1] + 1). Every step whose action equals LIBERO's settle action increments a
counter, so the settle prefix is observable. All numbers below are exact (integers in float32).
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_envs import base, evaluation, rollout

NOOP = jnp.asarray(rollout.NOOP_ACTION)


@dataclasses.dataclass(frozen=True)
class WindowConfig:
  ctrl_dt: float = 0.05
  episode_length: int = 12


@dataclasses.dataclass(frozen=True)
class Goal:
  name: str
  args: tuple


@dataclasses.dataclass(frozen=True)
class Problem:
  goal: tuple


class Scene:
  """Stands in for a compiled scene: `rollout.structure_key` compares `mj_model` by identity."""

  def __init__(self):
    self.mj_model = object()


SCENE, OTHER_SCENE = Scene(), Scene()


class WindowEnv(base.MjxEnv):
  suite, task, language = "toy", "window", "reach the window"

  def __init__(self, rows, scene=SCENE, goal="window", **overrides):
    super().__init__(base.override_config(WindowConfig(), overrides))
    self.init_states = np.asarray(rows, np.float64)
    self.scene, self.problem = scene, Problem((Goal(goal, ("x",)),))

  @classmethod
  def default_config(cls):
    return WindowConfig()

  @property
  def action_size(self):
    return 7

  def _state(self, data, info):
    x, lo = data["x"], data["lo"]
    success = (x >= lo) & (x < lo + 1.0)
    zero = jnp.zeros(())
    return base.State(data=data, obs={"x": x[None], "noops": data["noops"][None]}, reward=zero,
                      done=success.astype(jnp.float32), info={**info, "success": success})

  def reset_to_state(self, row, rng):
    data = {"x": row[0], "lo": row[1], "noops": jnp.zeros(()), "moves": jnp.zeros(())}
    return self._state(data, {"rng": rng})

  def reset(self, rng):
    return self.reset_to_state(jnp.asarray(self.init_states[0], jnp.float32), rng)

  def step(self, state, action):
    d = state.data
    is_noop = jnp.all(action == NOOP).astype(jnp.float32)
    data = {"x": d["x"] + action[0], "lo": d["lo"], "noops": d["noops"] + is_noop,
            "moves": d["moves"] + (1.0 - is_noop)}
    return self._state(data, state.info)


def push(amount):
  """Stateless policy: action[0] = amount for every world, gripper 0 (never the settle action)."""
  return lambda obs, key: jnp.zeros((obs["x"].shape[0], 7)).at[:, 0].set(amount)


class PushAtStep:
  """Stateful policy: moves +1 only on its k-th call after `init`, and only in worlds whose
  observation at `init` showed all 10 settle steps done (the carry keeps both)."""

  def __init__(self, k):
    self.k = k

  def init(self, obs, key):
    return jnp.zeros((), jnp.int32), obs["noops"][:, 0]

  def __call__(self, carry, obs, key):
    calls, noops_at_init = carry
    calls = calls + 1
    move = jnp.where((calls == self.k) & (noops_at_init == 10), 1.0, 0.0)
    return (calls, noops_at_init), jnp.zeros((obs["x"].shape[0], 7)).at[:, 0].set(move)


# Rows (x0, lo): success windows 3, 1 and 5 steps of +1 away, one starting inside its window.
ROWS = [(0.0, 3.0), (0.0, 1.0), (0.0, 5.0), (0.0, 0.0)]


def test_a_policy_that_does_nothing_never_succeeds_and_runs_max_steps():
  env = WindowEnv([(0.0, 3.0), (0.0, 1.0)])
  out = rollout.make_rollout(env, push(0.0), max_steps=12)(
    jnp.asarray(env.init_states), jnp.arange(2), jax.random.PRNGKey(0))
  assert not np.asarray(out.success).any()
  np.testing.assert_array_equal(out.steps, [12, 12])
  assert int(out.num_policy_steps) == 12


def test_success_is_latched_and_steps_count_policy_steps_only():
  env = WindowEnv(ROWS)
  # +1 per step leaves every window one step after entering it: success must stay latched and
  # the world frozen inside its window.
  out = rollout.make_rollout(env, push(1.0), max_steps=12)(
    jnp.asarray(env.init_states), jnp.arange(4), jax.random.PRNGKey(0))
  np.testing.assert_array_equal(out.success, [True, True, True, False])
  np.testing.assert_array_equal(out.steps[:3], [3, 1, 5])
  x = np.asarray(out.final_state.data["x"])
  np.testing.assert_array_equal(x[:3], [3.0, 1.0, 5.0])
  # World 3 starts inside its window, so it "succeeds" during the settle steps, which are not
  # checked; its first policy step leaves the window and it never succeeds again.
  assert x[3] == 12.0 and int(out.steps[3]) == 12
  # The settle action was sent exactly 10 times to every world, before any policy action.
  np.testing.assert_array_equal(out.final_state.data["noops"], [10] * 4)
  np.testing.assert_array_equal(out.final_state.data["moves"], [3, 1, 5, 12])


def test_first_policy_step_is_counted_even_if_already_successful():
  env = WindowEnv([(0.0, 0.0)])
  out = rollout.make_rollout(env, push(0.0), max_steps=5)(
    jnp.asarray(env.init_states), jnp.arange(1), jax.random.PRNGKey(0))
  assert bool(out.success[0]) and int(out.steps[0]) == 1


def test_loop_stops_once_every_world_is_done():
  env = WindowEnv([(0.0, 3.0), (0.0, 1.0)])
  out = rollout.make_rollout(env, push(1.0), max_steps=50)(
    jnp.asarray(env.init_states), jnp.arange(2), jax.random.PRNGKey(0))
  assert int(out.num_policy_steps) == 3


def test_stateful_policy_is_initialised_after_the_settle_steps():
  env = WindowEnv([(0.0, 1.0)])
  # Moves only on its 4th call: if init ran before the 10 settle steps, or settle steps reached
  # the policy, the move would come at a different step.
  out = rollout.make_rollout(env, PushAtStep(4), max_steps=12)(
    jnp.asarray(env.init_states), jnp.arange(1), jax.random.PRNGKey(0))
  assert bool(out.success[0]) and int(out.steps[0]) == 4


class WeightedPush:
  """A policy with weights: pushes by `params["w"].sum()`; `bind` swaps the weights."""

  def __init__(self, params):
    self.params = params

  def bind(self, params):
    return WeightedPush(params)

  def init(self, obs, key):
    return ()

  def __call__(self, carry, obs, key):
    return carry, jnp.zeros((obs["x"].shape[0], 7)).at[:, 0].set(self.params["w"].sum())


def test_policy_weights_are_a_program_argument_not_constants():
  env = WindowEnv([(0.0, 3.0)])
  big = {"w": jnp.full((4096,), 1.0 / 4096)}  # 16 KB of weights that sum to a +1 push
  r = rollout.make_rollout(env, WeightedPush(big), max_steps=12)
  out = r(jnp.asarray(env.init_states), jnp.arange(1), jax.random.PRNGKey(0))
  assert bool(out.success[0]) and int(out.steps[0]) == 3
  state = r.reset(jnp.asarray(env.init_states, jnp.float32), jnp.arange(1), jax.random.PRNGKey(0))
  hlo = r._run.lower(state, jax.random.PRNGKey(1), big).as_text()  # pylint: disable=protected-access
  # Closed-over weights would show up as `stablehlo.constant dense<...> : tensor<4096xf32>`.
  assert "tensor<4096xf32>" in hlo and not any(
    "constant" in line and "tensor<4096xf32>" in line for line in hlo.splitlines())
  # Other weights need no recompile and change the behaviour (+0.5 per step: 6 steps).
  r._params = {"w": jnp.full((4096,), 0.5 / 4096)}  # pylint: disable=protected-access
  out = r(jnp.asarray(env.init_states), jnp.arange(1), jax.random.PRNGKey(0))
  assert int(out.steps[0]) == 6 and r._run._cache_size() == 1  # pylint: disable=protected-access


def test_records_hold_the_pre_step_state_and_the_action():
  env = WindowEnv([(0.0, 3.0), (0.0, 100.0)])
  record = lambda state, action: {"x": state.data["x"], "a": action[:, 0]}  # noqa: E731
  out = rollout.make_rollout(env, push(1.0), max_steps=6, record=record)(
    jnp.asarray(env.init_states), jnp.arange(2), jax.random.PRNGKey(0))
  np.testing.assert_array_equal(out.records["x"][:, 1], np.arange(6.0))
  np.testing.assert_array_equal(out.records["a"][:, 1], np.ones(6))
  np.testing.assert_array_equal(out.records["x"][:3, 0], [0.0, 1.0, 2.0])  # 3 steps to success


def test_evaluate_task_chunks_and_pads_without_changing_results():
  env = WindowEnv(ROWS + [(0.0, 7.0)])
  whole = evaluation.evaluate_task(env, push(1.0), batch_size=8, max_steps=6)
  chunked = evaluation.evaluate_task(env, push(1.0), batch_size=2, max_steps=6)
  for r in (whole, chunked):
    np.testing.assert_array_equal(r.success, [True, True, True, False, False])
    np.testing.assert_array_equal(r.steps, [3, 1, 5, 6, 6])
    np.testing.assert_array_equal(r.init_indices, np.arange(5))
  assert whole.num_successes == 3 and whole.success_rate == pytest.approx(0.6)
  assert whole.mean_steps_success == pytest.approx(3.0)
  # More trials than rows cycle through the rows.
  more = evaluation.evaluate_task(env, push(1.0), trials=7, batch_size=4, max_steps=6)
  np.testing.assert_array_equal(more.init_indices, [0, 1, 2, 3, 4, 0, 1])
  np.testing.assert_array_equal(more.steps, [3, 1, 5, 6, 6, 3, 1])
  # max_steps defaults to the env's episode length.
  assert evaluation.evaluate_task(env, push(0.0)).max_steps == 12


def test_bad_arguments_name_the_problem():
  env = WindowEnv(ROWS)
  with pytest.raises(ValueError, match="max_steps >= 1"):
    rollout.make_rollout(env, push(0.0), max_steps=0)
  with pytest.raises(ValueError, match="noop_action has 3 entries"):
    rollout.make_rollout(env, push(0.0), max_steps=3, noop_action=(0, 0, 0))
  with pytest.raises(TypeError, match="must be callable"):
    rollout.as_policy(3)
  with pytest.raises(ValueError, match="trials and batch_size"):
    evaluation.evaluate_task(env, push(0.0), trials=0)


def _result(task, success, steps, task_id=0):
  return evaluation.TaskResult(
    suite="toy", task=task, task_id=task_id, language=task.replace("_", " "),
    init_indices=np.arange(len(success)), success=np.asarray(success, bool),
    steps=np.asarray(steps), max_steps=10, wall_time_s=1.0)


def test_table_and_json_report_per_task_and_suite_rates(tmp_path):
  suite = evaluation.SuiteResult("toy", (
    _result("pick_a", [True, True, False, True], [4, 6, 10, 8], 0),
    _result("pick_b", [False, False, False, False], [10] * 4, 1),
  ))
  table = evaluation.format_table([suite])
  lines = table.splitlines()
  assert "pick a" in lines[2] and "3/4" in lines[2] and "75.0%" in lines[2] and "6.0" in lines[2]
  assert "0/4" in lines[3] and "0.0%" in lines[3]
  assert "(suite)" in lines[4] and "3/8" in lines[4] and "37.5%" in lines[4]
  path = tmp_path / "out" / "eval.json"
  evaluation.write_json(str(path), evaluation.results_to_json([suite], policy="toy", seed=7))
  data = json.loads(path.read_text())
  assert data["policy"] == "toy" and data["protocol"]["num_noop"] == 10
  assert data["protocol"]["noop_action"] == [0, 0, 0, 0, 0, 0, -1]
  s = data["suites"]["toy"]
  assert s["num_trials"] == 8 and s["success_rate"] == 0.375
  assert s["tasks"][0]["success"] == [True, True, False, True]
  assert s["tasks"][0]["steps"] == [4, 6, 10, 8] and s["tasks"][1]["mean_steps_success"] is None
  assert data["overall"]["success_rate"] == 0.375
  assert [p.name for p in path.parent.iterdir()] == ["eval.json"]  # no temporary left behind


def test_tasks_of_one_structure_share_a_compiled_rollout_but_keep_their_rows():
  cache = {}
  policy = push(1.0)
  a = evaluation.evaluate_task(WindowEnv([(0.0, 3.0)]), policy, max_steps=6, cache=cache)
  b = evaluation.evaluate_task(WindowEnv([(0.0, 1.0), (0.0, 2.0)]), policy, max_steps=6,
                               cache=cache)
  assert len(cache) == 1  # one Rollout served both envs
  np.testing.assert_array_equal(a.steps, [3])
  np.testing.assert_array_equal(b.steps, [1, 2])  # b ran its own initial states
  # A different goal, model, policy object or setting is a different program.
  evaluation.evaluate_task(WindowEnv([(0.0, 3.0)], goal="other"), policy, max_steps=6,
                           cache=cache)
  evaluation.evaluate_task(WindowEnv([(0.0, 3.0)], scene=OTHER_SCENE), policy, max_steps=6,
                           cache=cache)
  evaluation.evaluate_task(WindowEnv([(0.0, 3.0)]), push(1.0), max_steps=6, cache=cache)
  evaluation.evaluate_task(WindowEnv([(0.0, 3.0)]), policy, max_steps=5, cache=cache)
  assert len(cache) == 5


def test_policy_pool_shares_only_task_agnostic_factories():
  built = []

  def factory(env):
    built.append(env)
    return push(1.0)

  pool = rollout.PolicyPool(factory)
  assert pool(WindowEnv(ROWS)) is not pool(WindowEnv(ROWS))  # not marked: one per task
  factory.task_agnostic = True
  pool = rollout.PolicyPool(factory)
  p1, p2 = pool(WindowEnv(ROWS)), pool(WindowEnv([(1.0, 2.0)]))
  p3 = pool(WindowEnv(ROWS, goal="other"))
  assert p1 is p2 and p3 is not p1 and len(built) == 4
  assert rollout.policy_factory("noop").task_agnostic


def test_cpu_xla_flag_is_added_only_where_jax_knows_it(monkeypatch):
  flag = "--xla_cpu_use_fusion_emitters=false"
  monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
  monkeypatch.setenv("JAX_PLATFORMS", "cpu")
  monkeypatch.setattr(jax, "__version__", "0.10.2")
  assert evaluation.configure_cpu_xla_flags()
  assert evaluation.os.environ["XLA_FLAGS"] == f"--xla_dump_to=/tmp/x {flag}"
  # jax >= 0.11 aborts on the unknown flag: never add it there (the GPU machine runs 0.11.2).
  monkeypatch.setenv("XLA_FLAGS", "")
  monkeypatch.setattr(jax, "__version__", "0.11.2")
  assert not evaluation.configure_cpu_xla_flags()
  assert evaluation.os.environ["XLA_FLAGS"] == ""
  # Nor when the run is meant for a GPU.
  monkeypatch.setattr(jax, "__version__", "0.10.2")
  monkeypatch.setenv("JAX_PLATFORMS", "cuda")
  assert not evaluation.configure_cpu_xla_flags() and evaluation.os.environ["XLA_FLAGS"] == ""


def test_policy_panel_frames_spread_the_keyframes_over_the_video():
  panel = np.stack([np.full((4, 4, 3), k, np.uint8) for k in range(3)])  # keyframe k is all k
  out = evaluation._panel_frames(panel, num_frames=7, size=8)  # pylint: disable=protected-access
  assert out.shape == (7, 8, 8, 3)
  np.testing.assert_array_equal(out[:, 0, 0, 0], [0, 0, 0, 1, 1, 2, 2])  # t * K // T
