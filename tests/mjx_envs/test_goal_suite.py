"""LIBERO-Goal: registry, task facts, one shared scene, init states, and one jitted MJX rollout.

Compile budget (2-core CPU): the ten Goal tasks share one model, so a single compiled rollout
covers them: twelve worlds, ten started from each task's initial state 0 with random actions, and
two scripted worlds in which the OSC controller hooks the top drawer's handle and pulls it open,
and pinches the stove knob and turns it (`test_fixtures.py` tests the fixtures without the robot).
"""

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
import numpy as np
import pytest

import mjx_envs
from mjx_envs import collision
from mjx_envs.bddl import Predicate
from mjx_envs.objects import fixtures
from mjx_envs.tasks import SUITES, init_states, suites
from mjx_envs.tasks.predicates import GoalChecker, PhysicsView

GOAL = "libero_goal"
TASKS = SUITES[GOAL].tasks
NOOP = np.array([0, 0, 0, 0, 0, 0, -1.0], np.float32)  # LIBERO's settle action
STEPS = 200

# libero.md section 1.3: (task.language, BDDL language, goal) in benchmark order.
FACTS = [
  ("open the middle drawer of the cabinet", "Open the middle layer of the drawer",
   [("Open", ("wooden_cabinet_1_middle_region",))]),
  ("put the bowl on the stove", "Put the bowl on the stove",
   [("On", ("akita_black_bowl_1", "flat_stove_1_cook_region"))]),
  ("put the wine bottle on top of the cabinet", "Put the wine bottle on the top of the drawer",
   [("On", ("wine_bottle_1", "wooden_cabinet_1_top_side"))]),
  ("open the top drawer and put the bowl inside",
   "Open the top layer of the drawer and put the bowl inside",
   [("In", ("akita_black_bowl_1", "wooden_cabinet_1_top_region"))]),
  ("put the bowl on top of the cabinet", "Put the bowl on the top of the drawer",
   [("On", ("akita_black_bowl_1", "wooden_cabinet_1_top_side"))]),
  ("push the plate to the front of the stove", "Push the plate to the front of the stove",
   [("On", ("plate_1", "main_table_stove_front_region"))]),
  ("put the cream cheese in the bowl", "Put the cream cheese on the bowl",
   [("On", ("cream_cheese_1", "akita_black_bowl_1"))]),
  ("turn on the stove", "Turn on the stove", [("Turnon", ("flat_stove_1",))]),
  ("put the bowl on the plate", "Put the bowl on the plate",
   [("On", ("akita_black_bowl_1", "plate_1"))]),
  ("put the wine bottle on the rack", "Put the wine bottle on the rack",
   [("On", ("wine_bottle_1", "wine_rack_1_top_region"))]),
]


def test_goal_suite_is_registered_in_benchmark_order():
  names = mjx_envs.list_tasks(GOAL)
  assert names == [f"{GOAL}/{t}" for t in TASKS] and len(names) == 10
  assert SUITES[GOAL].max_episode_steps == 300
  for task, (language, bddl_language, goal) in zip(TASKS, FACTS):
    problem = suites.problem(GOAL, task)
    assert task.replace("_", " ") == language
    assert problem.language == bddl_language
    assert [(p.name, p.args) for p in problem.goal] == goal
    assert [o.name for o in problem.objects] == [
      "akita_black_bowl_1", "cream_cheese_1", "wine_bottle_1", "plate_1"]


def test_goal_tasks_share_one_model_within_the_contact_budget():
  scenes = [suites.scene(GOAL, t) for t in TASKS]
  assert len({id(s.mj_model) for s in scenes}) == 1
  scene = scenes[0]
  m = scene.mj_model
  # libero.md 1.3: LIBERO-Goal's compiled model is nq/nv 41/37; our qpos layout matches it
  # (9 robot + 4 free objects + 3 drawers + 1 knob), plus 7 per mocap fixture in a state row.
  assert (m.nq, m.nv) == (41, 37)
  assert scene.state_size == 41 + 7 * 3
  mjx.put_model(m)  # raises on unsupported pairs (cylinder-box, ...)
  report = scene.contact_report()
  assert report["geom_pairs"] <= 100, report
  # The shared model keeps the contacts every task needs: each object can touch the table, the
  # bowl the top drawer it goes into, the bottle the rack it goes onto.
  pairs = {tuple(sorted((m.body(int(m.geom_bodyid[a])).name, m.body(int(m.geom_bodyid[b])).name)))
           for a, b in collision.candidate_pairs(m)}
  for pair in [("akita_black_bowl_1", "wooden_cabinet_1_top_drawer"),
               ("wine_bottle_1", "wine_rack_1"), ("akita_black_bowl_1", "cream_cheese_1"),
               ("flat_stove_1_knob", "gripper0_leftfinger"), ("plate_1", "table")]:
    assert tuple(sorted(pair)) in pairs, pair


def test_shipped_goal_states_regenerate_deterministically():
  """The first rows of a shipped file come back bit-for-bit from the task seed (C MuJoCo)."""
  task = TASKS[7]
  scene = suites.scene(GOAL, task)
  shipped = init_states.load(init_states.path_for(GOAL, task), scene.state_size)
  assert shipped.shape == (50, scene.state_size)
  again = init_states.generate(scene, suites.problem(GOAL, task), GOAL, task, n=3)
  np.testing.assert_allclose(again, shipped[:3], atol=1e-9)
  # Fixture poses vary per row (LIBERO resamples them at every reset, libero.md 6.3).
  assert np.ptp(shipped[:, scene.mj_model.nq:scene.mj_model.nq + 2], axis=0).max() > 1e-3


# ---- one jitted rollout: ten random worlds (one per task) and two scripted fixture worlds ----


def _hold_down(hand_xmat, finger_axis):
  """Rotation action [3] turning the hand to point down with its fingers opening along
  `finger_axis` (world xy unit vector; either sign), as an OSC axis-angle command in [-1, 1]."""
  r = hand_xmat.reshape(3, 3)
  y = jnp.array([finger_axis[0], finger_axis[1], 0.0])
  z = jnp.array([0.0, 0.0, -1.0])
  want = jnp.stack([jnp.cross(y, z), y, z], 1)
  errs = [w @ r.T for w in (want, want * jnp.array([-1.0, -1.0, 1.0]))]
  e = jnp.where(jnp.trace(errs[1]) > jnp.trace(errs[0]), errs[1], errs[0])
  ang = jnp.arccos(jnp.clip((jnp.trace(e) - 1.0) / 2.0, -1.0, 1.0))
  axis = jnp.array([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]])
  return jnp.clip(axis / (2.0 * jnp.sin(ang) + 1e-6) * ang / 0.5, -1.0, 1.0)


# Scripted phases: (end step, waypoint index, gripper, rotation mode), where the rotation mode is
# 0: hold the hand down with the fingers along the given axis, 1: turn about z, 2: none.
PHASES = ((10, 0, -1.0, 0), (30, 1, 1.0, 0), (50, 2, 1.0, 0), (110, 3, 1.0, 0), (STEPS, 3, 1.0, 0))
KNOB_PHASES = ((10, 0, -1.0, 0), (30, 1, -1.0, 0), (50, 2, -1.0, 0), (60, 2, 1.0, 0),
               (140, 2, 1.0, 1), (150, 2, -1.0, 2), (STEPS, 1, -1.0, 2))


def _script(t, eef, hand_xmat, targets, finger_axis, phases):
  ends = jnp.asarray([p[0] for p in phases])
  k = jnp.minimum(jnp.sum(t >= ends), len(phases) - 1)
  table = jnp.asarray([p[1:] for p in phases], jnp.float32)
  idx, grip, mode = table[k, 0].astype(jnp.int32), table[k, 1], table[k, 2]
  move = jnp.clip((jnp.asarray(targets)[idx] - eef) / 0.05, -1.0, 1.0)
  rot = jnp.where(mode == 0, _hold_down(hand_xmat, finger_axis),
                  jnp.where(mode == 1, jnp.array([0.0, 0.0, 0.6]), jnp.zeros(3)))
  act = jnp.concatenate([move, rot, grip[None]])
  return jnp.where(t < phases[0][0], jnp.asarray(NOOP), act)


def _fixture_targets(scene, row):
  """Grip-site waypoints from an initial state (C MuJoCo): [start, above, at, pulled] for the top
  drawer's handle, [start, above, at] for the knob ridge; and the drawer's outward direction."""
  m = scene.mj_model
  d = mujoco.MjData(m)
  init_states.apply_row(scene, row, d)
  def geom(body, half_x):  # the colliding box of `body` with this half-length along x
    return next(g for g in range(m.ngeom) if m.geom_bodyid[g] == m.body(body).id
                and m.geom_contype[g] and abs(m.geom_size[g][0] - half_x) < 1e-9)

  bar = d.geom_xpos[geom("wooden_cabinet_1_top_drawer", fixtures.HANDLE_HALF_LENGTH)].copy()
  ridge = d.geom_xpos[geom("flat_stove_1_knob", fixtures.KNOB_RIDGE_HALF[1])].copy()
  # The drawer opens along the cabinet's -y axis (its front's outward normal).
  out = d.xmat[m.body("wooden_cabinet_1").id].reshape(3, 3) @ np.array([0.0, -1.0, 0.0])
  # Closed fingers drop into the gap between the drawer front and the bar, then pull outwards.
  gap_width = fixtures.HANDLE_STANDOFF - fixtures.HANDLE_RADIUS
  gap = bar - out * (fixtures.HANDLE_STANDOFF - gap_width / 2)
  eef0 = d.site_xpos[m.site("gripper0_grip_site").id].copy()
  up = np.array([0.0, 0.0, 0.12])
  drawer = np.stack([eef0, gap + up, gap, gap + 0.2 * out])
  knob = np.stack([eef0, ridge + up, ridge])
  return drawer.astype(np.float32), knob.astype(np.float32), out[:2].astype(np.float32)


@pytest.fixture(scope="module")
def goal_rollout():
  env = mjx_envs.load(f"{GOAL}/{TASKS[0]}", render_cameras=())
  scene = env.scene
  rows = [init_states.load(init_states.path_for(GOAL, t), scene.state_size)[0] for t in TASKS]
  drawer, knob, out = _fixture_targets(scene, rows[0])
  rows = np.stack(rows + [rows[0], rows[0]]).astype(np.float32)
  b = rows.shape[0]
  acts = jax.random.uniform(jax.random.PRNGKey(0), (STEPS, b, 7), minval=-1.0, maxval=1.0)
  acts = acts.at[:10].set(NOOP)
  hand = env.arm.hand_body
  # Fingers open across the handle's gap for the hook (along x of a cabinet facing +-y) and
  # across the ridge for the knob (the ridge runs along the stove's x).
  hook_axis = jnp.asarray([out[1], -out[0]])
  knob_axis = jnp.asarray([0.0, 1.0])

  def run(rows, keys, acts):
    s0 = jax.vmap(env.reset_to_state)(rows, keys)

    def body(s, xs):
      t, a = xs
      eef, rot = s.obs["eef_pos"], s.data.xmat[:, hand]
      a = a.at[b - 2].set(_script(t, eef[b - 2], rot[b - 2], drawer, hook_axis, PHASES))
      a = a.at[b - 1].set(_script(t, eef[b - 1], rot[b - 1], knob, knob_axis, KNOB_PHASES))
      s = jax.vmap(env.step)(s, a)
      finite = (jnp.all(jnp.isfinite(s.data.qpos), -1) & jnp.all(jnp.isfinite(s.data.qvel), -1))
      return s, (finite, s.data.qpos)

    s, trace = jax.lax.scan(body, s0, (jnp.arange(STEPS), acts))
    return s0, s, trace

  keys = jax.random.split(jax.random.PRNGKey(1), b)
  s0, s, (finite, qpos) = jax.jit(run)(jnp.asarray(rows), keys, acts)
  return env, rows, s0, s, np.asarray(finite), np.asarray(qpos)


def _view(s, w):
  d = jax.tree_util.tree_map(lambda x: x[w], s.data)
  return PhysicsView.from_mjx(d)


@pytest.mark.slow
def test_every_goal_task_steps_200_random_steps_without_nan(goal_rollout):
  env, rows, s0, s, finite, qpos = goal_rollout
  assert finite.shape == (STEPS, 12) and finite.all()
  # LIBERO's 10 no-op steps leave the objects where the init state put them (2 mm: MJX float32
  # settles contacts slightly differently from the C MuJoCo that generated the states).
  obj = [env.scene.entities[o].qpos_adr for o in env.object_names]
  p0 = np.stack([rows[:10, a:a + 3] for a in obj], 1)
  p9 = np.stack([qpos[9, :10, a:a + 3] for a in obj], 1)
  assert np.abs(p9 - p0).max() < 2e-3
  assert np.abs(qpos[-1, :10, :7] - rows[:10, :7]).max() > 0.05  # random actions move the arm
  for w, task in enumerate(TASKS):
    # Each task's own goal is false at its start and evaluates (to a bool) after the rollout.
    goal = GoalChecker(env.scene, suites.problem(GOAL, task).goal)
    assert not bool(goal.check_view(_view(s0, w))), task
    assert np.asarray(goal.check_view(_view(s, w))).dtype == np.bool_


@pytest.mark.slow
def test_controller_pulls_the_top_drawer_open_by_its_handle(goal_rollout):
  env, _, s0, s, _, qpos = goal_rollout
  top = env.scene.entities["wooden_cabinet_1"].joint_qpos_adr[0]
  w = 10
  assert abs(qpos[49, w, top]) < 0.01  # closed until the hook starts pulling
  # Fully open: LIBERO's joint limit is -0.16 and Open needs < -0.14 (measured -0.16).
  assert qpos[-1, w, top] < -0.14
  opened = GoalChecker(env.scene, (Predicate("Open", ("wooden_cabinet_1_top_region",)),))
  assert not bool(opened.check_view(_view(s0, w))) and bool(opened.check_view(_view(s, w)))


@pytest.mark.slow
def test_controller_turns_the_stove_knob_on(goal_rollout):
  env, _, s0, s, _, qpos = goal_rollout
  knob = env.scene.entities["flat_stove_1"].joint_qpos_adr[0]
  w = 11
  assert abs(qpos[59, w, knob]) < 0.05  # not turned before the pinch (pads may nudge it)
  assert qpos[139, w, knob] > 0.5  # on (LIBERO: >= 0.5); measured ~1.6 rad
  turnon = GoalChecker(env.scene, suites.problem(GOAL, "turn_on_the_stove").goal)
  assert not bool(turnon.check_view(_view(s0, w))) and bool(turnon.check_view(_view(s, w)))
