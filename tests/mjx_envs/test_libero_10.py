"""LIBERO-10 (LIBERO-Long): registry, task facts, arenas, models, shipped initial states, goals.

Compile budget (2-core CPU). The ten tasks have nine distinct compiled models (the two
LIVING_ROOM_SCENE2 tasks share one). Everything but the MJX rollout runs on C MuJoCo, which needs
no compilation: the shipped states are checked for rest, and every task's goal is evaluated on a
hand-built goal state. `mjx.put_model` is called on all nine models; one jitted, batched MJX
rollout (slow, ~1 min: one compile) steps LIVING_ROOM_SCENE5 (the new arena, three mugs, two
plates). The same rollout passed on the study, white-cabinet, microwave and stove scenes when run
by hand; each further model would add a compile of about a minute.
"""

import functools

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
import numpy as np
import pytest

import mjx_envs
from mjx_envs import arena, collision
from mjx_envs.bddl import language_from_filename
from mjx_envs.bddl.__main__ import check_file
from mjx_envs.objects import make_object, study
from mjx_envs.robot import panda
from mjx_envs.tasks import SUITES, init_states, suites
from mjx_envs.tasks import scene as scene_lib
from mjx_envs.tasks.predicates import GoalChecker, PhysicsView, joint_kind

L10 = "libero_10"
TASKS = SUITES[L10].tasks
BASKET = "basket_1_contain_region"
COOK = "flat_stove_1_cook_region"

# libero.md section 1.4, in benchmark order: (scene, language, goal, (nq, nv)).
FACTS = [
  ("LIVING_ROOM_SCENE2", "put both the alphabet soup and the tomato sauce in the basket",
   [("In", ("alphabet_soup_1", BASKET)), ("In", ("tomato_sauce_1", BASKET))], (65, 57)),
  ("LIVING_ROOM_SCENE2", "put both the cream cheese box and the butter in the basket",
   [("In", ("cream_cheese_1", BASKET)), ("In", ("butter_1", BASKET))], (65, 57)),
  ("KITCHEN_SCENE3", "turn on the stove and put the moka pot on it",
   [("Turnon", ("flat_stove_1",)), ("On", ("moka_pot_1", COOK))], (24, 22)),
  ("KITCHEN_SCENE4", "put the black bowl in the bottom drawer of the cabinet and close it",
   [("Close", ("white_cabinet_1_bottom_region",)),
    ("In", ("akita_black_bowl_1", "white_cabinet_1_bottom_region"))], (26, 24)),
  ("LIVING_ROOM_SCENE5",
   "put the white mug on the left plate and put the yellow and white mug on the right plate",
   [("On", ("porcelain_mug_1", "plate_1")), ("On", ("white_yellow_mug_1", "plate_2"))], (44, 39)),
  ("STUDY_SCENE1", "pick up the book and place it in the back compartment of the caddy",
   [("In", ("black_book_1", "desk_caddy_1_back_contain_region"))], (23, 21)),
  ("LIVING_ROOM_SCENE6",
   "put the white mug on the plate and put the chocolate pudding to the right of the plate",
   [("On", ("porcelain_mug_1", "plate_1")),
    ("On", ("chocolate_pudding_1", "living_room_table_plate_right_region"))], (37, 33)),
  ("LIVING_ROOM_SCENE1", "put both the alphabet soup and the cream cheese box in the basket",
   [("In", ("alphabet_soup_1", BASKET)), ("In", ("cream_cheese_1", BASKET))], (44, 39)),
  ("KITCHEN_SCENE8", "put both moka pots on the stove",
   [("On", ("moka_pot_1", COOK)), ("On", ("moka_pot_2", COOK)), ("Turnon", ("flat_stove_1",))],
   (24, 22)),
  ("KITCHEN_SCENE6", "put the yellow and white mug in the microwave and close it",
   [("In", ("white_yellow_mug_1", "microwave_1_heating_region")), ("Close", ("microwave_1",))],
   (24, 22)),
]
IDS = [f"{i}_{scene}" for i, (scene, *_) in enumerate(FACTS)]  # short pytest ids, LIBERO's ids
SETTLE_SUBSTEPS = 150  # 0.3 s of C MuJoCo physics with the robot held, as the sampler does


def test_suite_is_registered_in_benchmark_order_with_libero_facts():
  names = mjx_envs.list_tasks(L10)
  assert names == [f"{L10}/{t}" for t in TASKS] and len(names) == len(FACTS)
  assert SUITES[L10].max_episode_steps == 520  # OpenVLA's / LeRobot's limit (libero.md 6.2)
  for task, (scene, language, goal, _) in zip(TASKS, FACTS):
    problem = suites.problem(L10, task)
    assert task.startswith(scene + "_")
    # LIBERO-10's task.language (file name) equals its BDDL language (libero.md 1.4).
    assert language_from_filename(task) == language == problem.language
    assert [(p.name, p.args) for p in problem.goal] == goal


def test_bddl_check_passes_on_every_file():
  for task in TASKS:
    result = check_file(suites.bddl_path(L10, task))
    assert result.parsed and result.built and not result.missing, result
    assert not result.unbound_regions, result


@pytest.mark.parametrize("kind, size, top, base, mounted, pitch", [
  ("living_room", (0.70, 1.6, 0.024), (0.0, 0.0, 0.41), (-0.51, 0.0, 0.42), False, 31.9),
  ("study", (1.0, 1.2, 0.05), (-0.2, 0.0, 0.867), (-0.75, 0.0, 0.912), True, 38.9),
])
def test_living_room_and_study_arenas_match_libero(kind, size, top, base, mounted, pitch):
  """libero.md section 2: table size and top-centre, robot base, agentview pitch (0.2 deg: the
  quaternions are given to 3 digits)."""
  m = arena.make_arena(kind).compile()
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  g = m.geom(arena.TABLE_GEOM).id
  np.testing.assert_allclose(2 * m.geom_size[g], size, atol=1e-12)
  np.testing.assert_allclose(d.geom_xpos[g] + [0, 0, m.geom_size[g][2]], top, atol=1e-12)
  assert arena.table_top_z(kind) == pytest.approx(top[2]) and arena.has_table(kind)
  assert arena.robot_base_pose(kind) == (base, (1.0, 0.0, 0.0, 0.0), mounted)
  assert arena.agentview_pitch_deg(kind) == pytest.approx(pitch, abs=0.2)
  # Under a table the floor meets only objects (falling off), never the robot.
  assert collision.category_of(m.geom_contype[m.geom(arena.FLOOR_GEOM).id],
                               m.geom_conaffinity[m.geom(arena.FLOOR_GEOM).id]) == (
    collision.Category.FLOOR)


def test_hinge_ranges_stay_radians_in_a_degree_spec():
  """`ObjectModel.add_to` converts hinge limits when the spec compiles angles in degrees
  (MuJoCo's default); the arenas compile in radians, where nothing changes."""
  for degree in (True, False):
    spec = mujoco.MjSpec()
    spec.compiler.degree = degree
    make_object("microwave", "microwave_1").add_to(spec, (0.0, 0.0, 0.0))
    make_object("flat_stove", "flat_stove_1").add_to(spec, (0.5, 0.0, 0.0))
    m = spec.compile()
    np.testing.assert_allclose(m.jnt_range[m.joint("microwave_1_door_joint").id], (-2.094, 0.0),
                               rtol=1e-12)
    np.testing.assert_allclose(m.jnt_range[m.joint("flat_stove_1_knob_joint").id],
                               (-0.005, 2.1), rtol=1e-12)


@functools.lru_cache(maxsize=None)
def _scene(task):
  return suites.scene(L10, task)


def test_models_match_libero_sizes_share_per_scene_and_fit_mjx():
  by_scene = {}
  for task, (scene_name, _, goal, (nq, nv)) in zip(TASKS, FACTS):
    scene = _scene(task)
    m = scene.mj_model
    # Same qpos layout as LIBERO: 9 robot + 7 per object + fixture joints (libero.md 1.4).
    assert (m.nq, m.nv) == (nq, nv), task
    by_scene.setdefault(scene_name, set()).add(id(m))
    report = scene.contact_report()
    assert report["geom_pairs"] <= 100, (task, report)
    # Each mover can touch what its goal puts it on or in (the body carrying the site).
    pairs = {frozenset(_root(m, m.geom_bodyid[g]) for g in p)
             for p in collision.candidate_pairs(m)}
    for pred, args in goal:
      if pred in ("On", "In"):
        mover, where = args
        support = where if where in scene.entities else scene.sites[where].parent
        if support is None:  # a table zone: the mover meets the table
          support = "table"
        assert frozenset((mover, support)) in pairs, (task, mover, support)
  assert all(len(ids) == 1 for ids in by_scene.values()), by_scene
  for ids in by_scene.values():
    model = next(_scene(t).mj_model for t in TASKS if id(_scene(t).mj_model) in ids)
    mjx.put_model(model)  # raises on unsupported pairs (cylinder-box, ...)


def _root(m, body):
  """The name of the top-level body under the world that holds `body` (object / fixture / table)."""
  while m.body_parentid[body] != 0:
    body = m.body_parentid[body]
  return m.body(int(body)).name


def _hold_robot_and_step(scene, d, substeps):
  """C MuJoCo physics with the arm and fingers pinned where they are (the sampler's settling)."""
  m = scene.mj_model
  adr = [m.jnt_qposadr[m.joint(j).id] for j in panda.ARM_JOINTS + panda.FINGER_JOINTS]
  dof = [m.jnt_dofadr[m.joint(j).id] for j in panda.ARM_JOINTS + panda.FINGER_JOINTS]
  q = d.qpos[adr].copy()
  for _ in range(substeps):
    mujoco.mj_step(m, d)
    d.qpos[adr] = q
    d.qvel[dof] = 0.0
  mujoco.mj_forward(m, d)


def _object_pos(scene, d):
  return np.array([d.qpos[scene.entities[o].qpos_adr:scene.entities[o].qpos_adr + 3]
                   for o in scene.object_names])


@pytest.mark.parametrize("task", TASKS, ids=IDS)
def test_shipped_states_are_settled_and_sample_the_fixture_poses(task):
  """`test_init_states.test_shipped_states_are_valid` checks every row of every suite (init
  predicates hold, no overlap, goal false); here: the rows are at rest, and fixtures move."""
  scene = _scene(task)
  m = scene.mj_model
  states = init_states.load(init_states.path_for(L10, task), scene.state_size)
  assert states.shape == (50, scene.state_size)
  d = mujoco.MjData(m)
  for row in states[:3]:
    init_states.apply_row(scene, row, d)
    # 0.3 s more of the env's physics (robot held) moves no object by 1 mm.
    before = _object_pos(scene, d)
    _hold_robot_and_step(scene, d, SETTLE_SUBSTEPS)
    assert np.abs(_object_pos(scene, d) - before).max() < 1e-3, task
  # Fixture poses are sampled per row (libero.md 6.3); the living-room scenes have none.
  if scene.fixture_names:
    assert np.ptp(states[:, m.nq:m.nq + 2], axis=0).max() > 1e-3
  else:
    assert scene.state_size == m.nq


def test_shipped_states_regenerate_deterministically():
  """The first rows of a shipped file come back bit-for-bit from the task seed (C MuJoCo)."""
  task = TASKS[3]
  scene = _scene(task)
  shipped = init_states.load(init_states.path_for(L10, task), scene.state_size)
  again = init_states.generate(scene, suites.problem(L10, task), L10, task, n=2)
  np.testing.assert_allclose(again, shipped[:2], atol=1e-9)


# ---- workspace offset and object yaw (LIBERO's placement samplers) -----------------------------

STUDY, KITCHEN3 = TASKS[5], TASKS[2]


def _zone_centres(scene, problem, d):
  """{zone site: (world xy of the site, xy centre of its BDDL range)} for the table's regions."""
  m = scene.mj_model
  out = {}
  for r in problem.regions:
    if r.ranges:
      x0, y0, x1, y1 = r.ranges[0]
      out[r.full_name] = (d.site_xpos[m.site(r.full_name).id][:2], ((x0 + x1) / 2, (y0 + y1) / 2))
  return out


def test_region_ranges_are_relative_to_the_workspace_offset():
  """LIBERO adds the table offset to every table region, in the zone sites and the samplers'
  `reference_pos`; only the study table is off the origin (-0.2, 0). The study file keeps
  LIBERO's numbers; its zones, fixtures and objects land 0.2 m towards the robot."""
  assert arena.workspace_offset("study") == (-0.2, 0.0)
  assert all(arena.workspace_offset(k) == (0.0, 0.0) for k in ("tabletop", "floor", "living_room"))
  for task, offset in ((STUDY, (-0.2, 0.0)), (KITCHEN3, (0.0, 0.0))):
    scene, problem = _scene(task), suites.problem(L10, task)
    m = scene.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    zones = _zone_centres(scene, problem, d)
    assert len(zones) >= 3, task
    for site_xy, centre in zones.values():
      np.testing.assert_allclose(site_xy, np.add(centre, offset), atol=1e-12)
  scene, problem = _scene(STUDY), suites.problem(L10, STUDY)
  states = init_states.load(init_states.path_for(L10, STUDY), scene.state_size)
  # Sampled fixture positions stay exactly inside range + offset (mocap: nothing moves them).
  x0, y0, x1, y1 = problem.region("study_table_desk_caddy_init_region").ranges[0]
  caddy = states[:, scene.mj_model.nq:scene.mj_model.nq + 2]
  assert np.all((caddy >= (x0 - 0.2, y0)) & (caddy <= (x1 - 0.2, y1)))
  # Objects: sampled inside range + offset, then settled by less than the sampler's 2 cm.
  for obj in scene.object_names:
    region = next(p.args[1] for p in problem.init if p.name == "On" and p.args[0] == obj)
    x0, y0, x1, y1 = problem.region(region).ranges[0]
    a = scene.entities[obj].qpos_adr
    xy = states[:, a:a + 2]
    slack = init_states.MAX_SETTLE_SHIFT
    lo, hi = (x0 - 0.2 - slack, y0 - slack), (x1 - 0.2 + slack, y1 + slack)
    assert np.all((xy >= lo) & (xy <= hi)), obj
  with pytest.raises(ValueError, match="desk_caddy_1_back_contain_region"):
    scene_lib.world_ranges(problem.region("desk_caddy_1_back_contain_region"), "study")


# World direction [rad] of each stand-in's asymmetric part in LIBERO's initial states, and that
# part's direction in the stand-in's frame (`mjx_envs.objects.kitchenware`: derived from LIBERO's
# asset collision boxes and the yaw its sampler gives each object class).
HANDLES = {"porcelain_mug": (np.pi / 2, 0.0), "white_yellow_mug": (-np.pi / 2, 0.0),
           "red_coffee_mug": (-np.pi / 2, 0.0), "moka_pot": (-np.pi / 2, np.pi)}
BOOK_YAW = (-0.75 * np.pi, -0.5 * np.pi)  # LIBERO's BlackBook rotation (-pi/2, -pi/4) about "x"
# Settling turns a resting object by < 0.05 degrees (measured); 2 degrees still tells facings apart.
YAW_TOL = np.radians(2.0)


def _yaw_tilt(quat):
  mat = np.zeros(9)
  mujoco.mju_quat2Mat(mat, np.asarray(quat, np.float64))
  r = mat.reshape(3, 3)
  return np.arctan2(r[1, 0], r[0, 0]), np.arccos(np.clip(r[2, 2], -1.0, 1.0))


def _wrap(a):
  return (a + np.pi) % (2 * np.pi) - np.pi


def test_shipped_states_face_objects_as_libero_does():
  """Every LIBERO-10 object stands upright; mug and moka-pot handles point where LIBERO's do, the
  book's yaw is spread over LIBERO's interval, everything else keeps yaw 0."""
  book = []
  for task in TASKS:
    scene = _scene(task)
    states = init_states.load(init_states.path_for(L10, task), scene.state_size)
    for obj in scene.object_names:
      a = scene.entities[obj].qpos_adr
      kind = scene.object_models[obj].type_name
      yaw, tilt = np.array([_yaw_tilt(q) for q in states[:, a + 3:a + 7]]).T
      assert tilt.max() < YAW_TOL, (task, obj, np.degrees(tilt.max()))
      if kind in HANDLES:
        world, local = HANDLES[kind]
        err = np.abs(_wrap(yaw + local - world))
      elif kind == "black_book":
        book.append(yaw)
        err = np.maximum(BOOK_YAW[0] - yaw, yaw - BOOK_YAW[1]).clip(0.0)
      else:
        err = np.abs(_wrap(yaw))
      assert err.max() < YAW_TOL, (task, obj, np.degrees(err.max()))
  # 50 uniform draws over 45 degrees: their range is under 20 degrees with probability ~1e-9.
  assert np.ptp(np.concatenate(book)) > np.radians(20.0)


# ---- hand-built goal states --------------------------------------------------------------------


def _drop_height(scene, d, x, y, top, exclude_body):
  """Height of the first surface below (x, y, top) that is not `exclude_body` (C ray cast)."""
  geomid = np.zeros(1, np.int32)
  # Groups 0-3: rendered and hidden collision geoms alike; the robot is far above every target.
  dist = mujoco.mj_ray(scene.mj_model, d, np.array([x, y, top]), np.array([0.0, 0.0, -1.0]),
                       None, 1, exclude_body, geomid)
  assert dist >= 0, (x, y, top)
  return top - dist


def _goal_state(scene, problem, row, skip=None):
  """C MuJoCo data that satisfies every goal predicate except `skip` (an index), settled.

  Movers are put where the predicate asks (on the target's centre; two on one site side by side,
  two in one region stacked), articulations are set, then the scene settles for 0.3 s with the
  robot held.
  """
  m = scene.mj_model
  d = mujoco.MjData(m)
  init_states.apply_row(scene, row, d)
  preds = [p for k, p in enumerate(problem.goal) if k != skip]
  for p in preds:  # articulations first: drawer regions move with their drawer
    if p.name in ("Close", "Turnon"):
      target = p.args[0]
      joints = (scene.sites[target].joint_names if target in scene.sites
                else scene.entities[target].joint_names)
      for j in joints:
        d.qpos[m.jnt_qposadr[m.joint(j).id]] = (
          init_states.CLOSED_QPOS[joint_kind(j)] if p.name == "Close" else 1.0)
  mujoco.mj_forward(m, d)
  placements = [p for p in preds if p.name in ("On", "In")]
  shared = {}
  for p in placements:
    shared.setdefault(p.args[1], []).append(p.args[0])
  for p in placements:
    mover, where = p.args
    model = scene.object_models[mover]
    e = scene.entities[mover]
    group = shared[where]
    if where in scene.entities:  # On(object, object): centred on it, resting on its top
      b = scene.entities[where].body_id
      xy = d.xpos[b][:2].copy()
      z = d.xpos[b][2] + scene.object_models[where].top_z - model.bottom_z + 0.002
    else:
      site = scene.sites[where]
      centre = d.site_xpos[site.site_id]
      # Two movers on one site stand side by side along their slimmer axis; two in one region
      # (the basket: two groceries do not fit side by side) are stacked, the second dropped on
      # the first.
      hx, hy = model.footprint()
      axis = 0 if hx <= hy else 1
      xy = centre[:2].copy()
      if len(group) > 1 and p.name == "On":
        xy[axis] += (group.index(mover) - 0.5) * 2 * (min(hx, hy) + 0.004)
      # `In`: drop from 2 cm under the region's top (the microwave's top and the cabinet's top
      # slab lie above their regions); `On`: from 0.15 m above the site (under the gripper).
      top = centre[2] + (site.size[2] - 0.02 if p.name == "In" else 0.15)
      z = _drop_height(scene, d, xy[0], xy[1], top, e.body_id) - model.bottom_z + 0.002
    # Yaw 0: the upright book's thickness along x fits the caddy's back slot (turned by pi).
    d.qpos[e.qpos_adr:e.qpos_adr + 7] = [xy[0], xy[1], z, 1.0, 0.0, 0.0, 0.0]
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
  _hold_robot_and_step(scene, d, SETTLE_SUBSTEPS)
  return d


@pytest.mark.parametrize("task", TASKS, ids=IDS)
def test_goal_holds_on_a_hand_built_goal_state_and_needs_every_conjunct(task):
  scene = _scene(task)
  problem = suites.problem(L10, task)
  row = init_states.load(init_states.path_for(L10, task), scene.state_size)[0]
  goal = GoalChecker(scene, problem.goal)
  d = mujoco.MjData(scene.mj_model)
  init_states.apply_row(scene, row, d)
  at_init = np.asarray(goal.each(PhysicsView.from_mujoco(d)))
  assert not at_init.all()
  done = _goal_state(scene, problem, row)
  each = np.asarray(goal.each(PhysicsView.from_mujoco(done)))
  assert each.all(), (task, [p.args for p, ok in zip(problem.goal, each) if not ok])
  # The success predicate is the conjunction: leaving out any conjunct that is false at the start
  # (KITCHEN_SCENE8's stove starts on) leaves the task unsolved, the other conjuncts still hold.
  for k in np.flatnonzero(~at_init):
    partial = np.asarray(goal.each(PhysicsView.from_mujoco(_goal_state(scene, problem, row, k))))
    assert not partial[k] and partial[np.arange(len(partial)) != k].all(), (task, k, partial)
    assert not bool(goal.check_view(PhysicsView.from_mujoco(_goal_state(scene, problem, row, k))))


def test_a_book_lying_across_the_back_slot_is_not_in_it():
  """`In` reads the book's origin (its bottom). Held or lying across the slot's walls, the origin
  is 1-3 mm under the rim (measured in expert rollouts), which must not count: the caddy's regions
  stop 3 cm under the rim. Standing on the slot's floor it does count. Geometry only (no physics):
  the predicate on the two origin heights, at the slot's centre."""
  scene, problem = _scene(STUDY), suites.problem(L10, STUDY)
  m = scene.mj_model
  row = init_states.load(init_states.path_for(L10, STUDY), scene.state_size)[0]
  d = mujoco.MjData(m)
  init_states.apply_row(scene, row, d)
  caddy = scene.entities["desk_caddy_1"]
  cw, cz = d.mocap_quat[caddy.mocap_id][0], d.mocap_quat[caddy.mocap_id][3]
  yaw = 2 * np.arctan2(cz, cw) + np.pi / 2  # the book's width across the slot
  e = scene.entities["black_book_1"]
  x, y = d.site_xpos[scene.sites["desk_caddy_1_back_contain_region"].site_id][:2]
  base = d.mocap_pos[caddy.mocap_id][2]
  goal = GoalChecker(scene, problem.goal)
  rim = base + study.CADDY_WALL_HEIGHT
  for z, inside in ((rim - 0.003, False), (rim - 0.0005, False), (base + 0.012, True)):
    d.qpos[e.qpos_adr:e.qpos_adr + 7] = [x, y, z, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
    mujoco.mj_forward(m, d)
    assert bool(goal.check_view(PhysicsView.from_mujoco(d))) == inside, (z - base, inside)


# ---- one batched MJX rollout ---------------------------------------------------------------

NOOP = np.array([0, 0, 0, 0, 0, 0, -1.0], np.float32)  # LIBERO's settle action
MJX_STEPS = 12


@pytest.mark.slow
@pytest.mark.parametrize("task", [TASKS[4]], ids=[IDS[4]])
def test_mjx_rollout_is_finite_keeps_objects_settled_and_unsolved(task):
  """Four worlds from states 0-3: ten no-op steps, then random actions."""
  env = mjx_envs.load(f"{L10}/{task}", render_cameras=())
  b = 4
  acts = jax.random.uniform(jax.random.PRNGKey(0), (MJX_STEPS, b, 7), minval=-1.0, maxval=1.0)
  acts = acts.at[:10].set(NOOP)

  def run(idx, keys, acts):
    s0 = jax.vmap(env.reset_to_index)(idx, keys)

    def body(s, a):
      s = jax.vmap(env.step)(s, a)
      return s, (s.data.qpos, s.reward)

    return jax.lax.scan(body, s0, acts)

  keys = jax.random.split(jax.random.PRNGKey(1), b)
  _, (qpos, reward) = jax.jit(run)(jnp.arange(b), keys, acts)
  qpos, reward = np.asarray(qpos), np.asarray(reward)
  assert np.isfinite(qpos).all()
  assert not reward.any()  # random actions for two steps solve no two-step task
  rows = env.init_states[:b]
  obj = [env.scene.entities[o].qpos_adr for o in env.object_names]
  # LIBERO's ten no-op steps leave the objects where the init state put them (2 mm: MJX float32
  # settles contacts slightly differently from the C MuJoCo that generated the states).
  drift = max(np.abs(qpos[9, :, a:a + 3] - rows[:, a:a + 3]).max() for a in obj)
  assert drift < 2e-3, drift
