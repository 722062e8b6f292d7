"""Scripted experts (`mjx_envs.experts`): success on sampled initial states, bounded actions,
jit/vmap consistency, no false success on a broken goal, and clear errors.

Compile budget (2-core CPU): the ten Spatial tasks share one model, so one compiled rollout covers
two Spatial tasks plus two broken-goal worlds (one batch of ten); each Object task has its own
model, so one Object task is rolled out (one more compile), plus the alphabet soup states whose
pinch used to blow up (one more compile). The per-task
success rates of all 20 tasks x 50 initial states are measured by
`python -m experiments.expert_sweep`, not here.
"""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_envs
from mjx_envs import experts, rollout
from mjx_envs.experts import grasps
from mjx_envs.tasks import SUITES, init_states, suites

SPATIAL, OBJECT = "libero_spatial", "libero_object"
SPATIAL_TASKS = (0, 4)  # between plate and ramekin; in the open top drawer (the hardest reach)
OBJECT_TASK = 9  # orange juice: a tall carton next to the basket
# Alphabet soup (a box-shaped can) on states 0-7: with the pads' contact friction 2 governing the
# pinch, 6 of 8 shot the can out of the closing fingers at 3.7-6.9 m/s (one went NaN, 2 succeeded).
# With the groceries' contact priority (`objects.groceries.PINCH_PRIORITY`) all 8 succeed and one
# (state 5) still shows a 5.5 m/s spike as the can turns in the closing fingers (CPU, 8 worlds in
# one batch, 2026-12-12).
PINCH_TASK, PINCH_STATES = 0, tuple(range(8))
STATES = (0, 1, 2, 3)


def _rows(suite, task_id, idx):
  task = SUITES[suite].tasks[task_id]
  table = init_states.load(init_states.path_for(suite, task), suites.scene(suite, task).state_size)
  return table[list(idx)]


def _run(env, rows, seed=0, record=lambda s, a: {"action": a}):
  expert = experts.make_expert(env)
  fn = rollout.make_rollout(env, expert, max_steps=env.config.episode_length, record=record)
  n = rows.shape[0]
  return expert, fn(jnp.asarray(rows, jnp.float32), jnp.arange(n, dtype=jnp.int32),
                    jax.random.PRNGKey(seed))


def _move_target_out_of_reach(env, rows):
  """Copies of `rows` with the plate (the goal target) moved 3 m to the robot's left, on the
  floor: the bowl can never be on it."""
  adr = env.mj_model.joint("plate_1_joint0").qposadr[0]
  rows = rows.copy()
  rows[:, adr:adr + 3] = (0.0, 3.0, 0.005)
  return rows


@pytest.fixture(scope="module")
def spatial_run():
  env = mjx_envs.load(f"{SPATIAL}/{SUITES[SPATIAL].tasks[0]}", render_cameras=())
  good = np.concatenate([_rows(SPATIAL, t, STATES) for t in SPATIAL_TASKS])
  broken = _move_target_out_of_reach(env, _rows(SPATIAL, 0, STATES[:2]))
  expert, result = _run(env, np.concatenate([good, broken]))
  return env, expert, good.shape[0], result


@pytest.mark.slow
def test_spatial_expert_succeeds_and_broken_goal_fails(spatial_run):
  """Two Spatial tasks x four initial states.

  The sweep's target is >= 95% per task; outcomes here are deterministic for a fixed seed on one
  platform, but MJX's float32 contact numerics make single episodes platform-dependent, so one
  failure in eight is tolerated (the property is that the expert solves these tasks).
  """
  _, _, n_good, result = spatial_run
  success, steps = np.asarray(result.success), np.asarray(result.steps)
  assert success[:n_good].sum() >= n_good - 1, (success, steps)
  # A pick and place takes well over 40 steps; success ends the episode before the limit.
  assert np.all((steps[:n_good][success[:n_good]] > 40) & (steps[:n_good][success[:n_good]] < 220))
  # Target out of reach: the episodes run to the limit and are not counted as successes.
  assert not success[n_good:].any() and np.all(steps[n_good:] == 220)


@pytest.mark.slow
def test_actions_stay_in_range_and_are_smooth(spatial_run):
  _, expert, _, result = spatial_run
  act = np.asarray(result.records["action"])  # [T, B, 7]
  steps = np.asarray(result.steps)
  valid = np.arange(act.shape[0])[:, None] < steps[None]  # entries past success are unused
  a = act[valid]
  assert np.isfinite(a).all() and np.abs(a).max() <= 1.0
  assert set(np.unique(a[:, 6])) <= {-1.0, 0.0, 1.0}  # open / hold (pulsed close) / close
  # Rate limit (ExpertConfig.max_action_delta) on the arm between consecutive policy steps.
  d = np.abs(np.diff(act[..., :6], axis=0))[valid[1:] & valid[:-1]]
  assert d.max() <= expert.config.max_action_delta + 1e-6


@pytest.mark.slow
def test_jitted_batched_step_matches_single_world_step(spatial_run):
  env, expert, _, result = spatial_run
  obs = jax.tree.map(lambda x: x[:3], result.final_state.obs)
  key = jax.random.PRNGKey(3)
  carry = jax.jit(expert.init)(obs, key)
  carry2, action, extras = jax.jit(expert.step)(carry, obs, key)
  assert action.shape == (3, env.action_size) and extras["phase"].shape == (3,)
  # World 1 through the unbatched API with the key the batched step gives it.
  one = jax.tree.map(lambda x: x[1], obs)
  c1 = jax.tree.map(lambda x: x[1], carry)
  _, a1, _ = expert.step_single(c1, one, jax.random.split(key, 3)[1])
  # Tolerance: the same float32 arithmetic, traced batched vs unbatched (XLA may reorder sums).
  np.testing.assert_allclose(np.asarray(action[1]), np.asarray(a1), atol=1e-5)
  assert int(carry2.t[0]) == 1


@pytest.mark.slow
def test_non_finite_observation_gives_the_safe_action(spatial_run):
  """A world whose physics blew up (NaN state) gets the settle action and keeps its carry; the
  other worlds of the batch are unaffected (same jitted program as above: no extra compile)."""
  _, expert, _, result = spatial_run
  obs = jax.tree.map(lambda x: x[:3], result.final_state.obs)
  key = jax.random.PRNGKey(3)
  carry = jax.jit(expert.init)(obs, key)
  _, clean_action, _ = jax.jit(expert.step)(carry, obs, key)
  name = f"privileged/{expert.spec.obj}_pos"
  bad = {**obs, name: obs[name].at[1, 2].set(jnp.nan)}
  carry2, action, extras = jax.jit(expert.step)(carry, bad, key)
  action = np.asarray(action)
  assert np.isfinite(action).all()
  np.testing.assert_array_equal(action[1], np.asarray(experts.SAFE_ACTION, np.float32))
  np.testing.assert_array_equal(np.asarray(extras["finite"]), [True, False, True])
  # The NaN world's carry is the one it had (its step counter did not advance, nothing is NaN).
  assert int(carry2.t[1]) == int(carry.t[1])
  assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(carry2))
  # Worlds 0 and 2 step exactly as without the NaN (per-world vmap; same float32 program).
  np.testing.assert_array_equal(action[[0, 2]], np.asarray(clean_action)[[0, 2]])


@pytest.mark.slow
def test_object_expert_succeeds():
  """One Object task (its own model: one more compile) x four initial states; one failure in four
  tolerated, as above.

  The orange-juice expert is below the sweep's target (33/50 on the CPU, 2026-12-12, on the
  states before their regeneration with converged settling: 3 NaN, 4 never lifted, 9 off target),
  so this only checks that it solves the task, not its rate; the outcome of a world depends on the
  batch it runs in and on the compiled step (MJX float32 contact numerics: one more observation
  output once moved states 0-3 from 4/4 to 2/4, see `libero_env.goal_target_key`).
  """
  task = SUITES[OBJECT].tasks[OBJECT_TASK]
  env = mjx_envs.load(f"{OBJECT}/{task}", render_cameras=())
  _, result = _run(env, _rows(OBJECT, OBJECT_TASK, STATES))
  success = np.asarray(result.success)
  assert success.sum() >= len(STATES) - 1, (success, np.asarray(result.steps))


@pytest.mark.slow
def test_object_expert_pinches_a_box_can_without_blowing_up():
  """Regression test of the pinch blow-up: LIBERO-Object alphabet soup on eight initial states
  (`PINCH_STATES`, one batch: MJX float32 contact numerics make single episodes batch- and
  platform-dependent, so the thresholds count worlds). Nothing may go NaN, at most one world may
  see the can move faster than a carry does (6 of 8 did before the fix), and at most one world
  may fail."""
  task = SUITES[OBJECT].tasks[PINCH_TASK]
  env = mjx_envs.load(f"{OBJECT}/{task}", render_cameras=())
  name = f"privileged/{experts.task_spec(env).obj}_pos"
  _, result = _run(env, _rows(OBJECT, PINCH_TASK, PINCH_STATES),
                   record=lambda s, a: {"obj": s.obs[name]})
  success, steps = np.asarray(result.success), np.asarray(result.steps)
  pos = np.asarray(result.records["obj"])  # [T, B, 3]
  valid = np.arange(pos.shape[0])[:, None] < steps[None]
  assert np.isfinite(pos[valid]).all()
  speed = np.linalg.norm(np.diff(pos, axis=0), axis=-1) / 0.05  # [T - 1, B] m/s
  speed = np.where(valid[1:] & valid[:-1], speed, 0.0)
  # A held object moves at <= ~0.25 m/s (OSC at 75% action); measured peak without the blow-up
  # 0.8 m/s (a lift start), with it 3.7-6.9 m/s.
  assert (speed.max(axis=0) >= 2.0).sum() <= 1, speed.max(axis=0)
  assert success.sum() >= len(PINCH_STATES) - 1, (success, steps)


def test_grasp_candidates_follow_the_object_shape():
  spatial = suites.scene(SPATIAL, SUITES[SPATIAL].tasks[0]).object_models
  bowl = grasps.grasp_set(spatial["akita_black_bowl_1"])
  # Four grip walls, fingers closing radially, hand tilted by the wall's flare (atan(0.01/0.048)).
  assert bowl.kind == "rim" and bowl.points.shape == (4, 3) and bowl.outer_only
  np.testing.assert_allclose(bowl.tilts, np.arctan2(0.010, 0.048), atol=1e-6)
  np.testing.assert_allclose(np.hypot(bowl.points[:, 0], bowl.points[:, 1]),
                             bowl.points[0, 0], atol=1e-6)
  carton = grasps.grasp_set(
    suites.scene(OBJECT, SUITES[OBJECT].tasks[OBJECT_TASK]).object_models["orange_juice_1"])
  # A square carton: both horizontal axes are candidates, pinched across its 5.25 cm width.
  assert carton.kind == "box" and not carton.outer_only
  np.testing.assert_allclose(carton.half_widths, [0.02625, 0.02625], atol=1e-6)
  np.testing.assert_allclose(np.diff(carton.axes), [np.pi / 2], atol=1e-6)
  with pytest.raises(ValueError, match="fixtures"):
    grasps.grasp_set(spatial["wooden_cabinet_1"])


def test_make_expert_rejects_what_it_cannot_do():
  env = mjx_envs.load(f"{OBJECT}/{SUITES[OBJECT].tasks[0]}", render_cameras=())
  with pytest.raises(ValueError, match="OSC scale"):
    experts.make_expert(env, max_dpos=0.1)
  goal = [types.SimpleNamespace(name="Open", args=("wooden_cabinet_1_top_region",))]
  fake = types.SimpleNamespace(problem=types.SimpleNamespace(goal=goal, source="x.bddl"),
                               scene=env.scene)
  with pytest.raises(ValueError, match=r"x.bddl: the scripted expert needs a goal \(On\|In"):
    experts.task_spec(fake)
  two = [types.SimpleNamespace(name="On", args=("a", "b"))] * 2
  fake = types.SimpleNamespace(problem=types.SimpleNamespace(goal=two, source="y.bddl"),
                               scene=env.scene)
  with pytest.raises(ValueError, match="one goal predicate, got 2"):
    experts.task_spec(fake)
