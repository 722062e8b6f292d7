"""LIBERO predicates (libero.md section 3) true and false on constructed states.

States are built in C MuJoCo on the real task scenes (fast, no compile) and checked with the same
JAX predicate code the envs run; one test runs the checker under jit + vmap on mjx.Data.
"""

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
import numpy as np
import pytest

from mjx_envs.bddl import Predicate
from mjx_envs.robot import panda
from mjx_envs.tasks import init_states, suites
from mjx_envs.tasks.predicates import GoalChecker, PhysicsView, PredicateError

SPATIAL = "libero_spatial"
OBJECT = "libero_object"
ON_COOKIES = "pick_up_the_black_bowl_on_the_cookie_box_and_place_it_on_the_plate"
IN_DRAWER = ("pick_up_the_black_bowl_in_the_top_drawer_of_the_wooden_cabinet_and_place_it_on"
             "_the_plate")
MILK = "pick_up_the_milk_and_place_it_in_the_basket"


class World:
  """C MuJoCo data on a task scene, started from one of its shipped initial states."""

  def __init__(self, suite, task, row=0):
    self.scene = suites.scene(suite, task)
    self.m = self.scene.mj_model
    self.d = mujoco.MjData(self.m)
    init_states.apply_row(self.scene, init_states.load(
      init_states.path_for(suite, task), self.scene.state_size)[row], self.d)
    self._robot = [self.m.jnt_qposadr[self.m.joint(j).id]
                   for j in panda.ARM_JOINTS + panda.FINGER_JOINTS]

  def adr(self, obj):
    return self.scene.entities[obj].qpos_adr

  def pos(self, obj):
    return self.d.xpos[self.scene.entities[obj].body_id].copy()

  def put(self, obj, xyz):
    a = self.adr(obj)
    self.d.qpos[a:a + 7] = [*xyz, 1, 0, 0, 0]
    self.d.qvel[:] = 0
    mujoco.mj_forward(self.m, self.d)

  def settle(self, steps=300):
    q = self.d.qpos[self._robot].copy()
    for _ in range(steps):
      mujoco.mj_step(self.m, self.d)
      self.d.qpos[self._robot] = q  # hold the robot (no controller here)
    mujoco.mj_forward(self.m, self.d)

  def check(self, *preds):
    checker = GoalChecker(self.scene, [Predicate(p[0], tuple(p[1:])) for p in preds])
    return [bool(x) for x in checker.each(PhysicsView.from_mujoco(self.d))]


def test_on_object_placed_beside_hovering():
  w = World(SPATIAL, suites.get_suite(SPATIAL).tasks[0])
  on = ("On", "akita_black_bowl_1", "plate_1")
  plate = w.pos("plate_1")
  # Resting on the plate (dropped from 1 cm, settled): z-order, contact and xy < 3 cm all hold.
  w.put("akita_black_bowl_1", plate + [0.005, -0.004, 0.02])
  w.settle()
  assert w.check(on) == [True]
  # Beside the plate, on the table: no contact, 12 cm away.
  w.put("akita_black_bowl_1", plate + [-0.12, 0.0, 0.002])
  w.settle()
  assert w.check(on) == [False]
  # Centred 5 mm above the plate top: z-order and xy hold, but there is no contact.
  w.put("akita_black_bowl_1", plate + [0.0, 0.0, 0.015])
  assert w.check(on) == [False]
  # The reverse is false too: the plate is below the bowl (z-order).
  w.put("akita_black_bowl_1", plate + [0.005, -0.004, 0.02])
  w.settle()
  assert w.check(("On", "plate_1", "akita_black_bowl_1")) == [False]


def test_on_object_needs_xy_within_3cm():
  w = World(SPATIAL, ON_COOKIES)
  on = ("On", "akita_black_bowl_1", "cookies_1")
  assert w.check(on) == [True]  # the shipped state stacks the bowl on the cookie box
  base = w.pos("cookies_1")
  a = w.adr("akita_black_bowl_1")
  # Shift the bowl 3.5 cm sideways, keeping its height: contact stays, xy fails.
  w.d.qpos[a:a + 2] = base[:2] + [0.035, 0.0]
  mujoco.mj_forward(w.m, w.d)
  assert w.check(("On", "akita_black_bowl_1", "cookies_1")) == [False]
  w.d.qpos[a:a + 2] = base[:2] + [0.02, 0.0]
  mujoco.mj_forward(w.m, w.d)
  assert w.check(on) == [True]


def test_on_site_band_and_parent_contact():
  w = World(SPATIAL, ON_COOKIES)  # bowl_2 starts on the cabinet's top side
  on_top = ("On", "akita_black_bowl_2", "wooden_cabinet_1_top_side")
  assert w.check(on_top) == [True]
  p = w.pos("akita_black_bowl_2")
  # 3 mm above the top: inside the height band, but no contact with the cabinet.
  w.put("akita_black_bowl_2", p + [0, 0, 0.003])
  assert w.check(on_top) == [False]
  # Table regions have no parent object: On is purely geometric (LIBERO's TargetZone).
  assert w.check(("On", "plate_1", "main_table_plate_region")) == [True]
  plate = w.pos("plate_1")
  w.put("plate_1", plate + [0, 0, 0.05])  # hovering 5 cm up: still within the 0.10 m band
  assert w.check(("On", "plate_1", "main_table_plate_region")) == [True]
  w.put("plate_1", plate + [0, 0, 0.12])  # above the band
  assert w.check(("On", "plate_1", "main_table_plate_region")) == [False]
  w.put("plate_1", plate + [0.03, 0, 0])  # outside the 2 cm x 2 cm region
  assert w.check(("On", "plate_1", "main_table_plate_region")) == [False]


def test_in_basket_inside_outside_and_z_slack():
  w = World(OBJECT, MILK)
  inside = ("In", "milk_1", "basket_1_contain_region")
  assert w.check(inside) == [False]  # starts on the floor, outside
  basket = w.pos("basket_1")
  w.put("milk_1", basket + [0.01, -0.01, 0.09])
  w.settle()
  assert w.check(inside) == [True]
  # In needs no contact: the site box alone decides, with its lower bound 1 cm lower (LIBERO).
  sid = w.scene.sites["basket_1_contain_region"].site_id
  lo = w.d.site_xpos[sid][2] - w.m.site_size[sid][2]
  for dz, expected in ((-0.005, True), (-0.015, False)):
    w.put("milk_1", [basket[0], basket[1], lo + dz])
    assert w.check(inside) == [expected], dz
  w.put("milk_1", basket + [0.07, 0.0, 0.07])  # past the 0.061 m half-width
  assert w.check(inside) == [False]


def test_articulation_predicates():
  w = World(SPATIAL, IN_DRAWER)
  top = w.scene.entities["wooden_cabinet_1"].joint_qpos_adr
  knob = w.scene.entities["flat_stove_1"].joint_qpos_adr[0]
  preds = (("Open", "wooden_cabinet_1_top_region"), ("Close", "wooden_cabinet_1_top_region"),
           ("Open", "wooden_cabinet_1"), ("Close", "wooden_cabinet_1"))
  assert w.check(*preds) == [True, False, True, False]  # shipped: top drawer open (-0.15)
  for q, expected in (((-0.13, 0, 0), [False, False, False, False]),  # neither: -0.14 < q < 0
                      ((0.005, 0.005, 0.005), [False, True, False, True]),
                      ((0.005, -0.15, 0.005), [False, True, True, False])):  # only the middle open
    w.d.qpos[list(top)] = q
    assert w.check(*preds) == expected, q
  for q, on, off in ((1.0, True, False), (0.2, False, False), (-0.003, False, True)):
    w.d.qpos[knob] = q
    assert w.check(("Turnon", "flat_stove_1"), ("Turnoff", "flat_stove_1")) == [on, off], q


def test_bad_predicate_arguments_are_named():
  scene = suites.scene(OBJECT, MILK)
  with pytest.raises(PredicateError, match="must be a site"):
    GoalChecker(scene, [Predicate("In", ("milk_1", "basket_1"))])
  with pytest.raises(PredicateError, match="no articulation joint"):
    GoalChecker(scene, [Predicate("Open", ("basket_1",))])
  with pytest.raises(PredicateError, match="'nothing_1' is neither"):
    GoalChecker(scene, [Predicate("On", ("milk_1", "nothing_1"))])


def test_goal_checker_under_jit_and_vmap():
  """The goal of a task evaluated on mjx.Data for two worlds: bowl on the plate vs beside it."""
  w = World(SPATIAL, suites.get_suite(SPATIAL).tasks[0])
  plate = w.pos("plate_1")
  w.put("akita_black_bowl_1", plate + [0.0, 0.0, 0.012])
  w.settle()
  on_plate = w.d.qpos.copy()
  w.put("akita_black_bowl_1", plate + [-0.12, 0.0, 0.002])
  w.settle()
  beside = w.d.qpos.copy()
  mocap_pos, mocap_quat = w.d.mocap_pos.copy(), w.d.mocap_quat.copy()
  goal = GoalChecker(w.scene, suites.problem(SPATIAL, suites.get_suite(SPATIAL).tasks[0]).goal)
  mx = mjx.put_model(w.m)

  @jax.jit
  @jax.vmap
  def success(qpos):
    d = mjx.make_data(w.m).replace(qpos=qpos, mocap_pos=jnp.asarray(mocap_pos),
                                   mocap_quat=jnp.asarray(mocap_quat))
    d = mjx.collision(mx, mjx.kinematics(mx, d))
    return goal(d)

  out = success(jnp.asarray(np.stack([on_plate, beside]), jnp.float32))
  assert out.tolist() == [True, False]
