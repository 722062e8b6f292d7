"""Articulated fixtures: LIBERO's joints, sites and sizes; Open/Close/Turnon/Turnoff and On/In on
fixture regions, each true and false on constructed states (C MuJoCo, no robot motion).

The robot opening the top drawer by its handle and turning the stove knob under the OSC
controller is tested on the shared Goal model in `test_goal_suite.py` (one compile for both).
"""

import math

import mujoco
import numpy as np
import pytest

from mjx_envs import collision
from mjx_envs.bddl import Predicate, parse_bddl
from mjx_envs.objects import fixtures, make_object
from mjx_envs.robot import panda
from mjx_envs.tasks import init_states, predicates, suites
from mjx_envs.tasks.scene import build_scene

_COLLIDING = {int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_CAPSULE)}
GOAL = "libero_goal"
TASK = "turn_on_the_stove"

# A LIBERO-10-style kitchen problem (LIBERO syntax, written for this test) with the microwave;
# the mug of KITCHEN_SCENE6 is replaced by a bowl, which has a stand-in.
MICROWAVE_BDDL = """
(define (problem LIBERO_Kitchen_Tabletop_Manipulation)
  (:domain robosuite)
  (:language put the bowl in the microwave and close it)
    (:regions
      (microwave_init_region
          (:target kitchen_table)
          (:ranges (
              (-0.01 0.33999999999999997 0.01 0.36)
            )
          )
          (:yaw_rotation (
              (0 0)
            )
          )
      )
      (bowl_init_region
          (:target kitchen_table)
          (:ranges (
              (-0.025 -0.025 0.025 0.025)
            )
          )
      )
      (top_side
          (:target microwave_1)
      )
      (heating_region
          (:target microwave_1)
      )
    )
  (:fixtures
    kitchen_table - kitchen_table
    microwave_1 - microwave
  )
  (:objects
    akita_black_bowl_1 - akita_black_bowl
  )
  (:obj_of_interest
    akita_black_bowl_1
    microwave_1
  )
  (:init
    (On akita_black_bowl_1 kitchen_table_bowl_init_region)
    (On microwave_1 kitchen_table_microwave_init_region)
    (Open microwave_1)
  )
  (:goal
    (And (In akita_black_bowl_1 microwave_1_heating_region) (Close microwave_1))
  )
)
"""


def _alone(type_name):
  spec = mujoco.MjSpec()
  spec.compiler.degree = False  # hinge ranges are radians (the arena sets this for every scene)
  model = make_object(type_name, f"{type_name}_1")
  model.add_to(spec, (0.0, 0.0, 0.0))
  return model, spec.compile()


@pytest.mark.parametrize("type_name, joints", [
  ("wooden_cabinet", {"top_level": (-0.16, 0.01), "middle_level": (-0.16, 0.01),
                      "bottom_level": (-0.16, 0.01)}),
  ("flat_stove", {"knob_joint": (-0.005, 2.1)}),
  ("microwave", {"door_joint": (-2.094, 0.0)}),
  ("wine_rack", {}),
])
def test_fixtures_have_libero_joints_and_few_colliding_primitives(type_name, joints):
  model, m = _alone(type_name)
  collision.check_categories(m)
  assert m.body_mocapid[m.body(model.name).id] >= 0  # pose set per world, one compiled model
  found = {m.joint(j).name.removeprefix(f"{model.name}_"): m.jnt_range[j] for j in range(m.njnt)}
  assert sorted(found) == sorted(joints)
  for name, rng in joints.items():
    np.testing.assert_allclose(found[name], rng, err_msg=name)
  colliding = [g for g in range(m.ngeom) if m.geom_contype[g]]
  # MJX pays per candidate pair: a handful of boxes/capsules, all STATIC (meet objects, gripper).
  assert 0 < len(colliding) <= 6
  for g in colliding:
    assert int(m.geom_type[g]) in _COLLIDING
    assert collision.category_of(m.geom_contype[g], m.geom_conaffinity[g]) == (
      collision.Category.STATIC)


def test_cabinet_handles_stand_off_the_drawer_fronts():
  """Each drawer has one colliding bar 0.0236 m in front of its front face (LIBERO's standoff),
  leaving a gap wider than a finger pad (8 mm) for a hook."""
  _, m = _alone("wooden_cabinet")
  for level, z in fixtures.HANDLE_Z.items():
    body = m.body(f"wooden_cabinet_1_{level}_drawer").id
    bars = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body and m.geom_contype[g]
            and m.geom_size[g][0] == pytest.approx(fixtures.HANDLE_HALF_LENGTH)]
    assert len(bars) == 1
    pos = m.geom_pos[bars[0]]
    assert pos[2] == pytest.approx(z)
    assert m.geom_size[bars[0]][1] == pytest.approx(fixtures.HANDLE_RADIUS)
    face = make_object("wooden_cabinet", "c").articulations[0].geoms[0]
    face_y = face.pos[1] - face.size[1]
    gap = (face_y - pos[1]) - fixtures.HANDLE_RADIUS
    assert gap == pytest.approx(0.0156, abs=1e-4) and gap > 2 * panda.PAD_RADIUS


def test_wine_rack_site_is_libero_s():
  _, m = _alone("wine_rack")
  site = m.site("wine_rack_1_top_region")
  np.testing.assert_allclose(site.pos, (0.0, -0.08003, 0.21745))
  np.testing.assert_allclose(site.size, (0.10087, 0.022, 0.00251))
  np.testing.assert_allclose(site.quat, (0.8549119, -0.5187733, 0.0, 0.0), atol=1e-6)


@pytest.mark.parametrize("type_name, joint, force", [
  ("wooden_cabinet", "middle_level", (0.0, -30.0, 0.0)),
  ("flat_stove", "knob_joint", (0.0, 0.0, 5.0)),
  ("microwave", "door_joint", (0.0, 0.0, -3.0)),
])
def test_articulations_move_freely_to_their_limits(type_name, joint, force):
  """A constant pull (force on a drawer, torque on the knob and the door) drives each joint to its
  far limit: nothing in the fixture jams it. 1 s of physics; it must get within 1 cm / 0.02 rad
  of the limit (soft limits let a pushed joint pass it a little, up to 0.1 here)."""
  model, m = _alone(type_name)
  d = mujoco.MjData(m)
  j = m.joint(f"{model.name}_{joint}")
  body = j.bodyid[0]
  for _ in range(500):
    if m.jnt_type[j.id] == mujoco.mjtJoint.mjJNT_SLIDE:
      d.xfrc_applied[body, :3] = force
    else:
      d.xfrc_applied[body, 3:] = force
    mujoco.mj_step(m, d)
  q = d.qpos[m.jnt_qposadr[j.id]]
  lo, hi = m.jnt_range[j.id]
  sign = -1.0 if (force[1] < 0 or force[2] < 0) else 1.0
  far = lo if sign < 0 else hi
  tol = 0.01 if m.jnt_type[j.id] == mujoco.mjtJoint.mjJNT_SLIDE else 0.02
  assert -tol < sign * (q - far) < 0.11, q


# ---- predicates on constructed states -----------------------------------------------------------


@pytest.fixture(scope="module")
def goal_scene():
  scene = suites.scene(GOAL, TASK)
  row = init_states.load(init_states.path_for(GOAL, TASK), scene.state_size)[0]
  return scene, row


@pytest.fixture(scope="module")
def microwave_scene():
  return build_scene(parse_bddl(MICROWAVE_BDDL, "microwave.bddl"))


def _check(scene, d, *preds):
  """Each predicate (name, *args) evaluated on C MuJoCo data after mj_forward."""
  mujoco.mj_forward(scene.mj_model, d)
  view = predicates.PhysicsView.from_mujoco(d)
  return [bool(predicates.GoalChecker(scene, (Predicate(p[0], tuple(p[1:])),)).check_view(view))
          for p in preds]


def _data(scene, row=None):
  d = mujoco.MjData(scene.mj_model)
  if row is not None:
    init_states.apply_row(scene, row, d)
  else:
    mujoco.mj_forward(scene.mj_model, d)
  return d


def _qadr(scene, joint):
  return scene.mj_model.jnt_qposadr[scene.mj_model.joint(joint).id]


def _place(scene, d, obj, pos, quat=(1.0, 0.0, 0.0, 0.0)):
  a = scene.entities[obj].qpos_adr
  d.qpos[a:a + 7] = [*pos, *quat]


@pytest.mark.parametrize("q, is_open, is_closed", [
  (-0.15, True, False), (-0.139, False, False), (-0.001, False, False), (0.005, False, True)])
def test_drawer_open_close_thresholds(goal_scene, q, is_open, is_closed):
  """LIBERO: a drawer region is open below -0.14, closed above 0."""
  scene, row = goal_scene
  d = _data(scene, row)
  d.qpos[_qadr(scene, "wooden_cabinet_1_middle_level")] = q
  assert _check(scene, d, ("Open", "wooden_cabinet_1_middle_region"),
                ("Close", "wooden_cabinet_1_middle_region")) == [is_open, is_closed]


def test_cabinet_open_is_any_drawer_close_is_all(goal_scene):
  scene, row = goal_scene
  d = _data(scene, row)
  levels = [_qadr(scene, f"wooden_cabinet_1_{lvl}_level") for lvl in ("top", "middle", "bottom")]
  d.qpos[levels] = [0.005, 0.005, 0.005]
  assert _check(scene, d, ("Open", "wooden_cabinet_1"), ("Close", "wooden_cabinet_1")) == [
    False, True]
  d.qpos[levels[2]] = -0.15  # only the bottom drawer open
  assert _check(scene, d, ("Open", "wooden_cabinet_1"), ("Close", "wooden_cabinet_1"),
                ("Open", "wooden_cabinet_1_top_region")) == [True, False, False]


@pytest.mark.parametrize("q, on, off", [
  (0.5, True, False), (0.499, False, False), (0.0, False, False), (-0.001, False, True)])
def test_knob_turnon_turnoff_thresholds(goal_scene, q, on, off):
  """LIBERO: the stove is on from 0.5 rad, off below 0."""
  scene, row = goal_scene
  d = _data(scene, row)
  d.qpos[_qadr(scene, "flat_stove_1_knob_joint")] = q
  assert _check(scene, d, ("Turnon", "flat_stove_1"), ("Turnoff", "flat_stove_1")) == [on, off]


@pytest.mark.parametrize("q, is_open, is_closed", [
  (-1.31, True, False), (-1.29, False, False), (-0.006, False, False), (-0.004, False, True)])
def test_microwave_door_thresholds(microwave_scene, q, is_open, is_closed):
  """LIBERO: the microwave is open below -1.3 rad, closed above -0.005 rad."""
  scene = microwave_scene
  d = _data(scene)
  d.qpos[_qadr(scene, "microwave_1_door_joint")] = q
  assert _check(scene, d, ("Open", "microwave_1"), ("Close", "microwave_1")) == [
    is_open, is_closed]


def test_articulation_predicates_reject_the_wrong_joint_kind(goal_scene):
  scene, _ = goal_scene
  with pytest.raises(predicates.PredicateError, match="knob joint"):
    predicates.GoalChecker(scene, (Predicate("Turnon", ("wooden_cabinet_1",)),))
  with pytest.raises(predicates.PredicateError, match="drawer or door"):
    predicates.GoalChecker(scene, (Predicate("Open", ("flat_stove_1",)),))


def _site(scene, d, name):
  sid = scene.sites[name].site_id
  return d.site_xpos[sid].copy(), d.site_xmat[sid].reshape(3, 3).copy()


# Objects are placed 0.5 mm into their support, so mj_forward reports the contact `On` needs.
SINK = 0.0005


def test_on_stove_burner(goal_scene):
  scene, row = goal_scene
  d = _data(scene, row)
  centre, _ = _site(scene, d, "flat_stove_1_cook_region")
  top = centre[2] + scene.sites["flat_stove_1_cook_region"].size[2]
  stove_top = top - 0.0025 + 0.02  # the burner block's top: 0.02 above the site centre
  _place(scene, d, "akita_black_bowl_1", (centre[0] + 0.02, centre[1], stove_top - SINK))
  assert _check(scene, d, ("On", "akita_black_bowl_1", "flat_stove_1_cook_region")) == [True]
  # Outside the burner's 7.5 cm half-width: on the block, but not on the cook region.
  _place(scene, d, "akita_black_bowl_1", (centre[0] + 0.08, centre[1], stove_top - SINK))
  assert _check(scene, d, ("On", "akita_black_bowl_1", "flat_stove_1_cook_region")) == [False]


def test_in_open_top_drawer(goal_scene):
  """`In` the drawer region follows the drawer: the same bowl position is inside when the drawer
  is open and outside (in front of the closed drawer's region) when it is closed."""
  scene, row = goal_scene
  d = _data(scene, row)
  top = _qadr(scene, "wooden_cabinet_1_top_level")
  d.qpos[top] = -0.15
  mujoco.mj_forward(scene.mj_model, d)
  centre, _ = _site(scene, d, "wooden_cabinet_1_top_region")
  _place(scene, d, "akita_black_bowl_1", centre - np.array([0, 0, 0.02]))
  assert _check(scene, d, ("In", "akita_black_bowl_1", "wooden_cabinet_1_top_region")) == [True]
  d.qpos[top] = 0.0
  assert _check(scene, d, ("In", "akita_black_bowl_1", "wooden_cabinet_1_top_region")) == [False]


def test_on_cabinet_top_side_needs_contact(goal_scene):
  scene, row = goal_scene
  d = _data(scene, row)
  centre, _ = _site(scene, d, "wooden_cabinet_1_top_side")
  cabinet = scene.entities["wooden_cabinet_1"]
  surface = d.mocap_pos[cabinet.mocap_id][2] + scene.object_models["wooden_cabinet_1"].top_z
  _place(scene, d, "akita_black_bowl_1", (centre[0], centre[1], surface - SINK))
  assert _check(scene, d, ("On", "akita_black_bowl_1", "wooden_cabinet_1_top_side")) == [True]
  # 2 cm above it, inside the site's height band but touching nothing: LIBERO needs contact.
  _place(scene, d, "akita_black_bowl_1", (centre[0], centre[1], surface + 0.02))
  assert _check(scene, d, ("On", "akita_black_bowl_1", "wooden_cabinet_1_top_side")) == [False]


def _bottle_on_shelf(scene, d, along):
  """Lays the bottle on the rack's upper shelf, axis up the slope, base `along` m from the
  shelf's centre (negative: towards the lip)."""
  rack = scene.entities["wine_rack_1"]
  rpos, rquat = d.mocap_pos[rack.mocap_id].copy(), d.mocap_quat[rack.mocap_id].copy()
  tilt = fixtures.RACK_SHELF_TILT
  slope = np.array([0.0, math.cos(tilt), math.sin(tilt)])
  normal = np.array([0.0, -math.sin(tilt), math.cos(tilt)])
  local = np.array([0.03, -0.0061, 0.25118]) + along * slope + (0.0045 + 0.015 - SINK) * normal
  rot = np.zeros(9)
  mujoco.mju_quat2Mat(rot, rquat)
  lie = -(math.pi / 2 - tilt)  # turns the bottle's axis (z) onto the slope
  quat = np.zeros(4)
  mujoco.mju_mulQuat(quat, rquat, np.array([math.cos(lie / 2), math.sin(lie / 2), 0.0, 0.0]))
  _place(scene, d, "wine_bottle_1", rpos + rot.reshape(3, 3) @ local, quat)


def test_on_wine_rack_top_region(goal_scene):
  """LIBERO's site check (R, not R^T) with its tilted site: a bottle lying on the shelf against
  the lip, or up to ~8 cm up the slope, is On; further up, or standing on the table, it is not."""
  scene, row = goal_scene
  pred = ("On", "wine_bottle_1", "wine_rack_1_top_region")
  d = _data(scene, row)
  for along, expected in ((-0.07, True), (0.0, True), (0.03, False)):
    _bottle_on_shelf(scene, d, along)
    assert _check(scene, d, pred) == [expected], along
  d = _data(scene, row)  # the initial state: upright on the table
  assert _check(scene, d, pred) == [False]


def test_on_table_region_in_front_of_the_stove(goal_scene):
  scene, row = goal_scene
  d = _data(scene, row)
  centre, _ = _site(scene, d, "main_table_stove_front_region")
  _place(scene, d, "plate_1", (centre[0], centre[1], 0.90 - SINK))
  pred = ("On", "plate_1", "main_table_stove_front_region")
  assert _check(scene, d, pred) == [True]
  _place(scene, d, "plate_1", (centre[0] + 0.05, centre[1], 0.90 - SINK))  # half-size 0.04
  assert _check(scene, d, pred) == [False]


def test_in_microwave_heating_region(microwave_scene):
  scene = microwave_scene
  d = _data(scene)
  centre, _ = _site(scene, d, "microwave_1_heating_region")
  pred = ("In", "akita_black_bowl_1", "microwave_1_heating_region")
  floor = centre[2] - 0.096 + 0.024  # the microwave's floor slab top
  _place(scene, d, "akita_black_bowl_1", (centre[0], centre[1], floor))
  assert _check(scene, d, pred) == [True]
  _place(scene, d, "akita_black_bowl_1", (centre[0], centre[1] - 0.2, 0.90))  # in front of it
  assert _check(scene, d, pred) == [False]
