"""LIBERO-Spatial / -Object task envs: registry, scenes, MJX acceptance, jitted rollouts.

Compile budget (2-core CPU): the ten Spatial tasks share one model, so one compiled rollout covers
them (a batch of four worlds started from four different tasks' states); the Object suite has one
model per task, so the default run rolls out one Object task and the `slow` test the other nine.
"""

import jax
import jax.numpy as jnp
from mujoco import mjx
import numpy as np
import pytest

import mjx_envs
from mjx_envs.bddl import BDDLError, parse_bddl, parse_bddl_file
from mjx_envs.objects import UnknownObjectTypeError
from mjx_envs.tasks import SUITES, init_states, suites
from mjx_envs.tasks.libero_env import LiberoTaskEnv
from mjx_envs.tasks.scene import SceneError, build_scene

SPATIAL, OBJECT = "libero_spatial", "libero_object"
NOOP = jnp.array([0, 0, 0, 0, 0, 0, -1.0], jnp.float32)  # LIBERO's settle action
# libero.md section 1: compiled-model sizes of LIBERO's own scenes, which our qpos layout matches.
LIBERO_NQ_NV = {SPATIAL: (48, 43), OBJECT: (58, 51)}


def test_list_tasks_in_benchmark_order():
  for suite in (SPATIAL, OBJECT):
    names = mjx_envs.list_tasks(suite)
    assert names == [f"{suite}/{t}" for t in SUITES[suite].tasks] and len(names) == 10
  assert mjx_envs.list_tasks(SPATIAL)[0].endswith(
    "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate")
  assert mjx_envs.list_tasks(OBJECT)[2].endswith(
    "pick_up_the_salad_dressing_and_place_it_in_the_basket")


def test_unknown_names_are_errors_naming_them():
  with pytest.raises(KeyError, match="pick_up_the_red_bowl"):
    mjx_envs.load("libero_spatial/pick_up_the_red_bowl")
  with pytest.raises(KeyError, match="no_such_task"):
    LiberoTaskEnv(SPATIAL, "no_such_task")
  with pytest.raises(KeyError, match="libero_90"):
    suites.get_suite("libero_90")


def test_bad_task_files_name_the_problem(tmp_path):
  text = open(suites.bddl_path(OBJECT, SUITES[OBJECT].tasks[0])).read()
  broken = tmp_path / "broken.bddl"
  broken.write_text(text.replace("(:goal (And", "(:goal (Andd"))
  with pytest.raises(BDDLError, match="unknown predicate 'Andd'") as e:
    parse_bddl_file(broken)
  assert str(e.value).startswith(f"{broken}:")
  # Parses, but names object types nobody built: all of them are listed at once.
  odd = parse_bddl(text.replace("- milk", "- yogurt").replace("- butter", "- wooden_tray"), "odd.bddl")
  with pytest.raises(UnknownObjectTypeError) as e:
    build_scene(odd)
  assert e.value.missing == ["wooden_tray", "yogurt"] and str(e.value).startswith("odd.bddl")
  with pytest.raises(SceneError, match="problem class 'LIBERO_Kitchen"):
    build_scene(parse_bddl(text.replace("LIBERO_Floor_Manipulation",
                                        "LIBERO_Kitchen_Manipulation")))
  # A region without ranges must name a site of its target.
  with pytest.raises(SceneError, match="basket_1_lid_region"):
    build_scene(parse_bddl(text.replace("(contain_region", "(lid_region").replace(
      "basket_1_contain_region", "basket_1_lid_region")))


@pytest.mark.parametrize("suite", [SPATIAL, OBJECT])
def test_every_task_builds_and_mjx_accepts_it(suite):
  models = set()
  for task in SUITES[suite].tasks:
    scene = suites.scene(suite, task)
    m = scene.mj_model
    models.add(id(m))
    mjx.put_model(m)  # raises on unsupported pairs (cylinder-box, ...)
    assert (m.nq, m.nv) == LIBERO_NQ_NV[suite]
    report = scene.contact_report()
    # The contact budget: ~10^2 candidate pairs, at most 64 contacts kept per step.
    assert report["geom_pairs"] <= 100, report
    assert mjx.make_data(m)._impl.contact.dist.shape == (64,)
  # All ten Spatial tasks differ only in their init predicates: one shared model.
  assert len(models) == (1 if suite == SPATIAL else 10)


def test_env_facts():
  spatial = [mjx_envs.load(n, render_cameras=()) for n in mjx_envs.list_tasks(SPATIAL)]
  assert all(e.mj_model is spatial[0].mj_model for e in spatial)
  e3 = spatial[3]
  assert e3.language == "pick up the black bowl on the cookie box and place it on the plate"
  assert e3.bddl_language == (
    "Pick the akita black bowl on the cookies box and place it on the plate")
  assert spatial[4].bddl_language.endswith(
    "in the top layer of the wooden cabinet and place it on the plate")
  assert e3.config.episode_length == 220
  obj = mjx_envs.load(mjx_envs.list_tasks(OBJECT)[3], render_cameras=())
  assert obj.language == "pick up the bbq sauce and place it in the basket"
  assert obj.bddl_language == "Pick the bbq sauce and place it in the basket"
  assert obj.config.episode_length == 280
  assert obj.init_states.shape == (50, 58) and e3.init_states.shape == (50, 48 + 14)
  assert mjx_envs.get_default_config(mjx_envs.list_tasks(OBJECT)[0]).episode_length == 280


# ---- a pick-and-place script in JAX (only for these tests; not the project's scripted expert).
# Phases are fixed step windows after LIBERO's 10 no-op steps; it reads privileged observations and
# the hand orientation and keeps the hand pointing down with the fingers along world x. It shows
# that a task is solvable in our scene and that its goal predicate fires.
# (end step, phase). Steps are control steps counted from the reset.
PHASES = ((10, "noop"), (35, "above"), (55, "descend"), (67, "close"), (90, "lift"),
          (120, "carry"), (140, "lower"), (150, "open"), (200, "retreat"))


def _phase_index(t):
  ends = jnp.asarray([e for e, _ in PHASES])
  return jnp.sum(t >= ends)


def _orientation_action(hand_xmat):
  """Rotation action steering the hand to z down, fingers (hand y) along world x."""
  r = hand_xmat.reshape(3, 3)
  rd = jnp.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # columns: x, y, z
  e = rd @ r.T
  # Fingers are symmetric: pick the closer of the two yaws (y or -y along world x).
  rd2 = rd * jnp.array([-1.0, -1.0, 1.0])
  e2 = rd2 @ r.T
  e = jnp.where(jnp.trace(e2) > jnp.trace(e), e2, e)
  ang = jnp.arccos(jnp.clip((jnp.trace(e) - 1.0) / 2.0, -1.0, 1.0))
  axis = jnp.array([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]])
  rotvec = axis / (2.0 * jnp.sin(ang) + 1e-6) * ang
  return jnp.clip(rotvec / 0.5, -1.0, 1.0)


def pick_and_place(t, eef_pos, hand_xmat, grasp, place):
  """Action [7] at control step `t`.

  Args:
    t: step index (int32 scalar).
    eef_pos: [3] grip-site position.
    hand_xmat: [9] or [3, 3] hand orientation.
    grasp: [3] where the grip site closes on the object.
    place: [3] where the grip site releases it.
  """
  k = _phase_index(t)
  up = jnp.array([0.0, 0.0, 0.12])
  targets = jnp.stack([eef_pos, grasp + up, grasp, grasp, grasp + up, place + up, place, place,
                       place + up])
  grip = jnp.array([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0, 1.0, -1.0, -1.0])
  target = targets[jnp.minimum(k, len(PHASES) - 1)]
  move = jnp.clip((target - eef_pos) / 0.05, -1.0, 1.0)
  act = jnp.concatenate([move, _orientation_action(hand_xmat), grip[jnp.minimum(k, 8)][None]])
  return jnp.where(k == 0, jnp.array([0, 0, 0, 0, 0, 0, -1.0]), act)


def _grasp_and_place(env, obs):
  """Where the scripted world grasps its goal object and releases it, from reset observations."""
  op, tp = obs["privileged/goal_object_pos"], obs["privileged/goal_target_pos"]
  if env.suite == SPATIAL:
    # Pinch the bowl's rim wall on the side away from the plate; release 2 cm above the plate.
    side = jnp.where(op[..., :1] < tp[..., :1], -1.0, 1.0)
    offset = jnp.concatenate([0.041 * side, jnp.zeros_like(side)], -1)
    return op + jnp.pad(offset, ((0, 0), (0, 1))) + jnp.array([0, 0, 0.042]), \
      tp + jnp.pad(offset, ((0, 0), (0, 1))) + jnp.array([0, 0, 0.06])
  # Pinch 2 cm below the top (a bottle at its neck, clear of the hand's collision box); release
  # 12 cm above the basket's contain site, which clears its walls.
  top = env.scene.object_models[env.problem.goal[0].args[0]].top_z
  return op + jnp.array([0, 0, max(top - 0.02, 0.0)]), tp + jnp.array([0, 0, 0.12])


def _rollout(env, rows, steps=200, noops=10, seed=0, index=None, scripted=()):
  """A reset + `steps` control steps under one jit: `noops` no-ops, then random actions, except
  for the worlds in `scripted`, which run `pick_and_place` on their goal.

  Resets with `reset_to_state(rows)`, or with `reset_to_index(index)` when `index` is given.
  """
  b = rows.shape[0]
  acts = jax.random.uniform(jax.random.PRNGKey(seed), (steps, b, 7), minval=-1.0, maxval=1.0)
  acts = acts.at[:noops].set(NOOP)
  names = env.object_names
  is_scripted = jnp.isin(jnp.arange(b), jnp.asarray(scripted, jnp.int32))
  hand = env.arm.hand_body

  def run(rows, keys, acts):
    if index is None:
      s0 = jax.vmap(env.reset_to_state)(rows, keys)
    else:
      s0 = jax.vmap(env.reset_to_index)(jnp.asarray(index), keys)
    grasp, place = _grasp_and_place(env, s0.obs)

    def body(s, xs):
      t, a = xs
      script = jax.vmap(pick_and_place, in_axes=(None, 0, 0, 0, 0))(
        t, s.obs["eef_pos"], s.data.xmat[:, hand], grasp, place)
      s = jax.vmap(env.step)(s, jnp.where(is_scripted[:, None], script, a))
      finite = (jnp.all(jnp.isfinite(s.data.qpos), axis=-1)
                & jnp.all(jnp.isfinite(s.data.qvel), axis=-1))
      pos = jnp.stack([s.obs[f"privileged/{o}_pos"] for o in names], 1)
      return s, (finite, pos, s.info["success"])

    s, trace = jax.lax.scan(body, s0, (jnp.arange(steps), acts))
    return s0, s, trace

  keys = jax.random.split(jax.random.PRNGKey(seed + 1), b)
  return jax.jit(run)(jnp.asarray(rows, jnp.float32), keys, acts)


def _row(suite, task, i):
  return init_states.load(init_states.path_for(suite, task),
                          suites.scene(suite, task).state_size)[i]


SCRIPTED = (4, 5)  # the spatial_rollout worlds that run the pick-and-place script


@pytest.fixture(scope="module")
def spatial_rollout():
  """Six worlds on the shared Spatial model: random actions from tasks 0, 3 (bowl on cookies),
  4 (open drawer) and 7 (bowl on stove), and the pick-and-place script in task 0 (states 0, 3)."""
  picks = [(0, 5), (3, 6), (4, 7), (7, 8), (0, 0), (0, 3)]
  tasks = [SUITES[SPATIAL].tasks[t] for t, _ in picks]
  env = mjx_envs.load(f"{SPATIAL}/{tasks[0]}", render_cameras=())
  rows = np.stack([_row(SPATIAL, SUITES[SPATIAL].tasks[t], i) for t, i in picks])
  return env, rows, _rollout(env, rows, scripted=SCRIPTED)


@pytest.fixture(scope="module")
def object_rollout():
  """Salad dressing (an upright bottle, cans, flat boxes): two random worlds."""
  task = SUITES[OBJECT].tasks[2]
  env = mjx_envs.load(f"{OBJECT}/{task}", render_cameras=())
  index = [0, 31]
  rows = np.stack([_row(OBJECT, task, i) for i in index])
  return env, rows, _rollout(env, rows, index=index)


@pytest.mark.parametrize("which", ["spatial_rollout", "object_rollout"])
def test_200_random_steps_stay_finite_and_start_at_rest(which, request):
  env, rows, (s0, s, (finite, pos, success)) = request.getfixturevalue(which)
  assert finite.shape == (200, rows.shape[0]) and bool(finite.all())
  assert not bool(s0.info["success"].any())
  # After LIBERO's 10 no-op steps nothing has moved: the shipped states are at rest under MJX.
  # Tolerance 2 mm: MJX (float32, 4 Newton iterations) settles contacts slightly differently
  # from the C MuJoCo that generated the states.
  p0 = np.stack([s0.obs[f"privileged/{o}_pos"] for o in env.object_names], 1)
  assert np.abs(np.asarray(pos[9]) - p0).max() < 2e-3
  # Random actions do move the robot.
  assert np.abs(np.asarray(s.data.qpos[:, :7]) - rows[:, :7]).max() > 0.05


def test_scripted_pick_and_place_reaches_the_goal(spatial_rollout):
  """A Spatial task is solvable in our scene under MJX and its goal predicate fires.

  Two scripted worlds; the script is open-loop in its phases and grasp outcomes under MJX are
  sensitive to numerics (a different batch size changes them), so one success of two is
  required: the property tested is solvability and the predicate, not the script's rate
  (measured 4/6 on task 0's first six states).
  """
  env, _, (s0, s, (_, pos, success)) = spatial_rollout
  goal = env.object_names.index("akita_black_bowl_1")
  w = list(SCRIPTED)
  assert not bool(success[:55, w].any())  # no success before the bowl was even grasped
  lifted = np.asarray(pos[89, w, goal, 2] - s0.obs["privileged/goal_object_pos"][w, 2]) > 0.08
  placed = np.asarray(success[-1, w])
  assert (lifted & placed).any(), (lifted, placed)


def test_reset_sets_fixture_poses_and_privileged_obs(spatial_rollout):
  env, rows, (s0, _, _) = spatial_rollout
  nq = env.mj_model.nq
  b = rows.shape[0]
  np.testing.assert_allclose(np.asarray(s0.data.mocap_pos), rows[:, nq:].reshape(b, 2, 7)[..., :3],
                             atol=1e-6)
  np.testing.assert_allclose(np.asarray(s0.data.qpos), rows[:, :nq], atol=1e-6)
  obs = s0.obs
  np.testing.assert_allclose(obs["privileged/goal_target_pos"], obs["privileged/plate_1_pos"])
  np.testing.assert_allclose(obs["privileged/goal_object_pos"],
                             obs["privileged/akita_black_bowl_1_pos"])
  # Task 4's world: the open top drawer (qpos -0.15) is in the fixture observation.
  assert float(obs["privileged/wooden_cabinet_1_qpos"][2, 0]) == pytest.approx(-0.15, abs=1e-6)
  assert set(np.asarray(s0.info["init_index"]).tolist()) == {-1}


def test_reset_to_index_picks_the_shipped_row(object_rollout):
  env, rows, (s, _, _) = object_rollout
  np.testing.assert_allclose(np.asarray(s.data.qpos), env.init_states[[0, 31]], atol=1e-6)
  assert np.asarray(s.info["init_index"]).tolist() == [0, 31]
  site = env.scene.sites["basket_1_contain_region"].site_id
  np.testing.assert_allclose(s.obs["privileged/goal_target_pos"], s.data.site_xpos[:, site])


@pytest.mark.slow
@pytest.mark.parametrize("task", [t for i, t in enumerate(SUITES[OBJECT].tasks) if i != 2])
def test_every_object_task_rolls_out(task):
  """The other nine Object models (one compile each): 200 steps, one world."""
  env = mjx_envs.load(f"{OBJECT}/{task}", render_cameras=())
  rows = _row(OBJECT, task, 0)[None]
  s0, _, (finite, pos, _) = _rollout(env, rows)
  assert bool(finite.all())
  p0 = np.stack([s0.obs[f"privileged/{o}_pos"] for o in env.object_names], 1)
  assert np.abs(np.asarray(pos[9]) - p0).max() < 2e-3
