"""LIBERO-10 multi-stage experts: microwave door, low drawer close, shared regions, slot, grasps.

Fast tests (C MuJoCo observations, no compile): the door's geometry as the skill reads it from the
compiled microwave, the planner's stages and `make_expert`'s dispatch for task 9 (it raised before
the door skill existed), the refusal to open a door, the place-aware grasp choice for the bowl
into task 3's drawer (`place_grasp`), the book's turn onto the caddy's slot (`reorient`: which
stages need it, the place yaw), and the side-by-side place targets of two objects sharing a
region (`shared_region`, task 8's moka pots). Physics (slow; one compile each of task 9's and
task 3's kitchens, 40-110 s apiece on a shared 2-core CPU): the door skill alone swings the
microwave door shut, and the drawer skill alone shuts task 3's bottom drawer, from the shipped
initial states, each judged by LIBERO's own `Close` predicate (`predicates.GoalChecker`). Per-task
success rates of the full experts come from `python -m experiments.expert_sweep --suite
libero_10`, not from here.
"""

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
import numpy as np
import pytest

import mjx_envs
from mjx_envs import experts
from mjx_envs.bddl import Predicate
from mjx_envs.experts import (articulated, door, grasps, place_grasp, reorient, sequence,
                              shared_region)
from mjx_envs.experts.planner import Stage, plan_stages
from mjx_envs.objects import fixtures
from mjx_envs.tasks import init_states, predicates, suites

L10 = "libero_10"
TASK9 = suites.get_suite(L10).tasks[9]
MICROWAVE, MUG = "microwave_1", "white_yellow_mug_1"
STATES = (0, 1)  # the compile dominates on a 2-core CPU


@pytest.fixture(scope="module")
def env():
  return mjx_envs.load(f"{L10}/{TASK9}", render_cameras=())


def test_door_geometry_matches_the_fixture(env):
  """The skill's door frame, from the compiled model, is the fixture's panel: it runs along +x of
  the hinge (0.259 m), closing moves it towards +y, its outer face is 2.5 cm in front of the hinge
  line and its top edge half the panel's height above the hinge. float32 geometry: 1e-6 m."""
  jp = articulated.joint_part(env.scene, MICROWAVE, f"{MICROWAVE}_door_joint")
  panel = fixtures.microwave("m").articulations[0].geoms[0]  # the panel box, hinge frame
  e, m, length, outer, top = door._door_frame(jp)  # pylint: disable=protected-access
  np.testing.assert_allclose(e, [1.0, 0.0, 0.0], atol=1e-6)
  np.testing.assert_allclose(m, [0.0, 1.0, 0.0], atol=1e-6)
  np.testing.assert_allclose(length, panel.pos[0] + panel.size[0], atol=1e-6)
  np.testing.assert_allclose(outer, panel.pos[1] - panel.size[1], atol=1e-6)
  np.testing.assert_allclose(top, panel.size[2], atol=1e-6)
  np.testing.assert_allclose(jp.anchor, fixtures.DOOR_HINGE_POS, atol=1e-6)


def test_task9_plan_and_dispatch(env):
  stages = plan_stages(env.problem, env.scene)
  # The microwave starts open (:init), so no open stage; the door closes after the place.
  assert stages == (Stage("pick_place", MUG, f"{MICROWAVE}_heating_region", 0),
                    Stage("close", MICROWAVE, goal_index=1))
  expert = experts.make_expert(env)
  assert isinstance(expert, sequence.SequenceExpert)
  assert expert.spec.stages == (f"pick_place:{MUG}", f"close:{MICROWAVE}")
  assert isinstance(expert.skills[1], experts.MoveSkill)
  assert expert.skills[1].move_names == ("above", "descend", "contact", "swing", "back_off")


def test_door_skill_refuses_to_open_and_non_doors(env):
  with pytest.raises(ValueError, match="opening the door of 'microwave_1' has no skill"):
    door.door_skill(env.scene, MICROWAVE, closing=False)
  with pytest.raises(ValueError, match="needs exactly one door joint"):
    door.door_skill(env.scene, MUG)


def _initial_obs(env, task, index=0, hand=False):
  """Privileged observations of shipped initial state `index`, from C MuJoCo (no compile); with
  `hand`, also the initial grip-site pose (`eef_pos`, xyzw `eef_quat`)."""
  m = env.scene.mj_model
  d = mujoco.MjData(m)
  row = init_states.load(init_states.path_for(L10, task), env.scene.state_size)[index]
  init_states.apply_row(env.scene, row, d)
  obs = env._extra_obs(mjx.put_data(m, d))  # pylint: disable=protected-access
  obs = {k: jnp.asarray(v) for k, v in obs.items()}
  if hand:
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "gripper0_grip_site")
    wxyz = np.zeros(4)
    mujoco.mju_mat2Quat(wxyz, d.site_xmat[site])
    obs["eef_pos"] = jnp.asarray(d.site_xpos[site], jnp.float32)
    obs["eef_quat"] = jnp.asarray(np.r_[wxyz[1:], wxyz[:1]], jnp.float32)
  return obs


def test_bowl_grasp_for_the_drawer_keeps_the_palm_off_the_cabinet():
  """Task 3: in the rollouts of the first four states the scripted expert alone pinched the bowl's
  wall towards the cabinet (its palm then stopped over the cabinet, 13 cm above the drawer floor);
  the place-aware choice takes a wall whose fingers run along the cabinet's front (within 30
  degrees) and never one that scores worse at the place than the expert's own choice."""
  task = suites.get_suite(L10).tasks[3]
  env3 = mjx_envs.load(f"{L10}/{task}", render_cameras=())
  expert = experts.make_expert(env3)
  wrapped = [s for s in expert.skills if isinstance(s, place_grasp.PlaceAwareGrasp)]
  assert len(wrapped) == 1 and wrapped[0].spec.obj == "akita_black_bowl_1"
  skill = wrapped[0]
  for index in range(4):
    obs = _initial_obs(env3, task, index, hand=True)
    pick, place = (np.asarray(x) for x in skill.scores(obs))
    own = int(np.argmax(pick))
    chosen = int(skill.init_single(obs).candidate)
    assert place[chosen] >= place[own], (index, pick, place)
    _, axes = grasps.candidate_grasps(skill.spec.grasp, obs["privileged/akita_black_bowl_1_pos"],
                                      obs["privileged/akita_black_bowl_1_quat"])
    # The cabinet faces +y (yaw pi): its front runs along x.
    assert abs(np.cos(float(axes[chosen]))) > np.cos(np.radians(30)), (index, np.asarray(axes))


def test_only_the_book_needs_turning_and_its_hand_turns_onto_the_slot():
  """`reorient.needs_turn` holds for LIBERO-10 task 5's book into the caddy's back slot and for no
  other pick-and-place stage of the four suites; the skill's place yaw puts the fingers along the
  slot's narrow axis (world x with the caddy at yaw pi), in the grasps' yaw range."""
  for suite in ("libero_spatial", "libero_object", "libero_goal", L10):
    for i, name in enumerate(suites.get_suite(suite).tasks):
      problem, scene = suites.problem(suite, name), suites.scene(suite, name)
      for st in plan_stages(problem, scene):
        turns = st.kind == "pick_place" and reorient.needs_turn(scene, st.target, st.place)
        assert turns == (suite == L10 and i == 5), (suite, i, st)
  task = suites.get_suite(L10).tasks[5]
  env5 = mjx_envs.load(f"{L10}/{task}", render_cameras=())
  expert = experts.make_expert(env5)
  assert isinstance(expert, sequence.SequenceExpert)
  assert expert.spec.stages == ("pick_place:black_book_1",)
  obs = _initial_obs(env5, task, hand=True)
  yaw_grasp, yaw_place = np.asarray(expert.skills[0].prepare(obs, None))
  fingers = yaw_place - np.pi / 2  # the fingers close along the hand's y axis
  assert abs(np.sin(fingers)) < 1e-5  # along world x
  assert -np.pi / 4 <= yaw_place < 3 * np.pi / 4 and -np.pi / 4 <= yaw_grasp < 3 * np.pi / 4


def test_two_pots_go_to_the_two_sides_of_the_stove():
  """Task 8 ("put both moka pots on the stove"): both places aim into the cook region, the first
  pot to the side away from the second pot, the second to the side it comes from, their targets
  apart by twice the spread (both pots' radii plus the gap) and inside the region's half-size
  (LIBERO's On tests the origin). Exact geometry: float32, 1e-6 m."""
  task = suites.get_suite(L10).tasks[8]
  env8 = mjx_envs.load(f"{L10}/{task}", render_cameras=())
  expert = experts.make_expert(env8)
  first, second = [s for s in expert.skills if isinstance(s, shared_region.OffsetPlace)]
  assert (first.skill.spec.obj, second.skill.spec.obj) == ("moka_pot_1", "moka_pot_2")
  obs = _initial_obs(env8, task)
  centre = np.asarray(obs["privileged/goal0_target_pos"])
  np.testing.assert_array_equal(centre, obs["privileged/goal1_target_pos"])
  a, b = (np.asarray(p._offset(obs)) for p in (first, second))  # pylint: disable=protected-access
  radius = env8.scene.object_models["moka_pot_1"].radius
  np.testing.assert_allclose(np.linalg.norm(a - b), 2 * radius + 2 * shared_region.GAP, atol=1e-6)
  toward = np.asarray(obs["privileged/moka_pot_2_pos"])[:2] - centre[:2]
  assert a[:2] @ toward < 0 < b[:2] @ toward and a[2] == b[2] == 0.0
  half = env8.scene.sites["flat_stove_1_cook_region"].size
  assert np.all(np.abs(a[:2]) < half[:2]) and np.all(np.abs(b[:2]) < half[:2])
  # The wrapped expert sees the moved target; everything else is passed through.
  seen = first._shifted(obs, jnp.asarray(a))  # pylint: disable=protected-access
  np.testing.assert_allclose(seen["privileged/goal0_target_pos"], centre + a, atol=1e-6)
  assert seen["privileged/moka_pot_1_pos"] is obs["privileged/moka_pot_1_pos"]


def _drive(env, task, skill, goal, steps):
  """Runs `skill` alone from the settled shipped initial states `STATES` of `task` until it reports
  done everywhere (at most `steps` steps), then 20 still steps (the noop action: the arm holds its
  pose, the gripper opens). Returns (done [B], `goal` holds at the end [B], the final obs)."""
  table = init_states.load(init_states.path_for(L10, task), env.scene.state_size)
  rows = jnp.asarray(table[list(STATES)], jnp.float32)
  batch = rows.shape[0]
  reset, step = jax.jit(jax.vmap(env.reset_to_state)), jax.jit(jax.vmap(env.step))
  holds = jax.jit(jax.vmap(predicates.GoalChecker(env.scene, goal, "test")))
  init, policy_step = jax.jit(skill.init), jax.jit(skill.step)
  state = reset(rows, jax.random.split(jax.random.PRNGKey(0), batch))
  noop = jnp.tile(jnp.asarray([0, 0, 0, 0, 0, 0, -1.0], jnp.float32), (batch, 1))
  for _ in range(10):  # LIBERO's settle steps
    state = step(state, noop)
  assert not np.asarray(holds(state.data)).any()  # the goal does not hold at the start
  carry = init(state.obs, jax.random.PRNGKey(1))
  key = jax.random.PRNGKey(2)
  done = np.zeros(batch, bool)
  for _ in range(steps):
    key, k = jax.random.split(key)
    carry, action, extras = policy_step(carry, state.obs, k)
    assert np.all(np.isfinite(np.asarray(action))) and np.all(np.abs(np.asarray(action)) <= 1.0)
    state = step(state, action)
    done = np.asarray(extras["done"])
    if done.all():
      break
  for _ in range(20):
    state = step(state, noop)
  return done, np.asarray(holds(state.data)), state.obs


@pytest.mark.slow
def test_door_skill_closes_the_microwave_from_its_initial_states(env):
  """From the shipped initial states (door at -1.6 rad, LIBERO's Open) the skill alone must report
  done, and LIBERO's Close (q > -0.005) must hold 20 steps after the hand has backed off (the door
  has no spring, but a hand left on the face or a rebound off the stop would show). Measured:
  closed after ~100 steps in both states, done ~15 steps later; 250 steps leave room for a retry."""
  done, closed, obs = _drive(env, TASK9, door.door_skill(env.scene, MICROWAVE),
                             (Predicate("Close", (MICROWAVE,)),), 250)
  assert done.all() and closed.all(), (done, obs[f"privileged/{MICROWAVE}_qpos"])


@pytest.mark.slow
def test_low_drawer_close_shuts_the_bottom_drawer():
  """LIBERO-10 task 3's bottom drawer starts open (q = -0.15) with its handle 4 cm above the
  table: the downward-hand close (`articulated._close_low_drawer`) must reach LIBERO's Close
  (q > 0) in both states. Before the tilted hand the palm met the middle drawer's handle and the
  push stalled at q = -0.009; the horizontal hand never got down to the handle at all."""
  task = suites.get_suite(L10).tasks[3]
  env3 = mjx_envs.load(f"{L10}/{task}", render_cameras=())
  region = "white_cabinet_1_bottom_region"
  skill = articulated.drawer_skill(env3.scene, region, opening=False)
  assert skill.move_names == ("above", "descend", "push", "back_off")
  done, closed, obs = _drive(env3, task, skill, (Predicate("Close", (region,)),), 250)
  assert done.all() and closed.all(), (done, obs["privileged/white_cabinet_1_qpos"])
