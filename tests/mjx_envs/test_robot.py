"""Panda model: compiles, MJX accepts it, kinematics match the DH table, contact pairs are few."""

import math

import mujoco
from mujoco import mjx
from mujoco.mjx._src import collision_driver  # MJX's own pair enumeration, to cross-check ours
import numpy as np
import pytest

from mjx_envs import arena, collision
from mjx_envs.robot import panda, panda_params, scene


@pytest.fixture(scope="module", params=["tabletop", "floor"])
def model(request):
  return scene.make_panda_model(request.param, with_box=True)


def _forward(m, arm_q):
  d = mujoco.MjData(m)
  d.qpos[:7] = arm_q
  d.qpos[7:9] = panda.INIT_FINGER_QPOS
  mujoco.mj_forward(m, d)
  return d


def test_model_compiles_with_contract_names_and_mjx_accepts_it(model):
  m = model
  for kind, names in (
    (mujoco.mjtObj.mjOBJ_JOINT, panda.ARM_JOINTS + panda.FINGER_JOINTS),
    (mujoco.mjtObj.mjOBJ_ACTUATOR, panda.ARM_ACTUATORS + panda.FINGER_ACTUATORS),
    (mujoco.mjtObj.mjOBJ_BODY, (panda.HAND_BODY,)),
    (mujoco.mjtObj.mjOBJ_SITE, (panda.GRIP_SITE,)),
    (mujoco.mjtObj.mjOBJ_CAMERA, (panda.WRIST_CAMERA, arena.AGENTVIEW)),
    (mujoco.mjtObj.mjOBJ_GEOM, panda.PAD_GEOMS),
  ):
    for name in names:
      assert mujoco.mj_name2id(m, kind, name) >= 0, f"missing {kind.name} {name}"
  # Robot first: 7 arm + 2 finger joints, then the box's free joint; 9 actuators.
  assert m.nq == 9 + 7 and m.nv == 9 + 6 and m.nu == 9
  assert [m.joint(n).qposadr[0] for n in panda.ARM_JOINTS] == list(range(7))
  collision.check_categories(m)
  mx = mjx.put_model(m)
  assert mx.nq == m.nq


def test_contact_pairs_are_few_and_match_mjx(model):
  m = model
  ours = {tuple(sorted(p)) for p in collision.candidate_pairs(m)}
  theirs = {tuple(sorted((g1, g2))) for g1, g2, _ in collision_driver.geom_pairs(m)}
  assert ours == theirs
  names = collision.describe_pairs(m)
  slots = mjx.make_data(m)._impl.contact.dist.shape[0]
  print(f"{len(names)} candidate pairs, {slots} contact slots: {names}")
  # Only the 3 gripper capsules and the box collide: gripper x {table top, or floor without a
  # table}, gripper x box, box x {floor, table top}.
  tabletop = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, arena.TABLE_GEOM) >= 0
  assert len(names) == 3 + 3 + (2 if tabletop else 1)
  if tabletop:  # the floor under the table meets objects only
    assert not any(n.startswith(arena.FLOOR_GEOM + "-gripper") for n in names)
  assert slots <= 100


def test_uncategorised_geom_is_reported():
  spec = scene.make_panda_spec("floor", with_box=False)
  spec.worldbody.add_body(name="stray").add_geom(name="stray_geom", size=[0.1, 0, 0])
  with pytest.raises(ValueError, match="stray_geom"):
    collision.check_categories(spec.compile())


def test_arm_collision_capsules_meet_objects_only():
  without = scene.make_panda_model("floor", with_box=True)
  spec = arena.make_arena("floor")
  panda.add_panda(spec, (-0.6, 0, 0), mounted=False, arm_collision=True)
  box = spec.worldbody.add_body(name="box", pos=[0, 0, 0.02])
  box.add_freejoint()
  collision.apply(box.add_geom(name="box_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02] * 3),
                  collision.Category.OBJECT)
  m = spec.compile()
  arm = [g for g in range(m.ngeom) if m.geom_contype[g] == collision.ARM]
  assert len(arm) == 3
  pairs = collision.describe_pairs(m)
  added = set(pairs) - set(collision.describe_pairs(without))
  assert added == {f"robot0_link{i}_collision-box_geom" for i in (5, 6, 7)}
  with pytest.raises(ValueError, match="robot0_base"):
    panda.add_panda(spec, (0, 0, 0))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_forward_kinematics_matches_dh_table(seed):
  m = scene.make_panda_model("floor", with_box=False)
  rng = np.random.default_rng(seed)
  lo, hi = np.array(panda_params.JOINT_LIMITS).T
  q = rng.uniform(lo, hi) if seed else panda.INIT_ARM_QPOS
  d = _forward(m, q)
  base = np.array(arena.robot_base_pose("floor")[0])
  fk = panda.dh_forward_kinematics(q)
  hand = m.body(panda.HAND_BODY).id
  sid = m.site(panda.GRIP_SITE).id
  # Independent paths (MuJoCo body tree vs DH matrix products), both float64: agree to 1e-9.
  np.testing.assert_allclose(d.xpos[hand], fk["hand"][:3, 3] + base, atol=1e-9)
  np.testing.assert_allclose(d.xmat[hand].reshape(3, 3), fk["hand"][:3, :3], atol=1e-9)
  np.testing.assert_allclose(d.site_xpos[sid], fk["grip_site"][:3, 3] + base, atol=1e-9)
  np.testing.assert_allclose(d.site_xmat[sid].reshape(3, 3), fk["grip_site"][:3, :3], atol=1e-9)


def test_dh_table_gives_frankas_zero_pose_and_flange_geometry():
  # Franka's documented zero configuration: flange at (0.088, 0, 0.926) in the base frame, tool axis
  # pointing straight down.
  fk = panda.dh_forward_kinematics(np.zeros(7))
  np.testing.assert_allclose(fk["flange"][:3, 3], [0.088, 0.0, 0.926], atol=1e-12)
  np.testing.assert_allclose(fk["flange"][:3, 2], [0, 0, -1], atol=1e-12)
  # The grip site is 0.097 m beyond the hand frame along the tool axis.
  np.testing.assert_allclose(fk["grip_site"][:3, 3] - fk["hand"][:3, 3], [0, 0, -0.097], atol=1e-12)
  with pytest.raises(ValueError, match="7 joint angles"):
    panda.dh_forward_kinematics(np.zeros(6))


def test_initial_pose_points_down_like_libero():
  m = scene.make_panda_model("tabletop", with_box=False)
  d = _forward(m, panda.INIT_ARM_QPOS)
  hand = m.body(panda.HAND_BODY).id
  quat_xyzw = np.roll(d.xquat[hand], -1)
  if quat_xyzw[0] < 0:
    quat_xyzw = -quat_xyzw
  # LIBERO observes robot0_eef_quat ~ (0.9996, 0, -0.027, 0) at the initial joints (libero.md 5.3);
  # our kinematics give -0.0284 for y (3.25 deg tilt vs LIBERO's 3.1; LIBERO's joints carry noise).
  np.testing.assert_allclose(quat_xyzw, [0.9996, 0.0, -0.027, 0.0], atol=2e-3)
  tool_axis = d.xmat[hand].reshape(3, 3)[:, 2]
  assert tool_axis @ np.array([0, 0, -1.0]) > math.cos(math.radians(4))
  # Fingers open along world y (across the table, as seen from agentview).
  finger_axis = d.xmat[hand].reshape(3, 3)[:, 1]
  assert abs(finger_axis[1]) > 0.99
  # The wrist camera looks along the tool axis, with image-up toward the hand's +x (forward).
  cam = m.camera(panda.WRIST_CAMERA).id
  cam_mat = d.cam_xmat[cam].reshape(3, 3)
  assert -cam_mat[:, 2] @ tool_axis > 0.999
  assert m.cam_fovy[cam] == pytest.approx(75.0)
  # The eef sits above the table in front of the base, clear of it.
  grip = d.site_xpos[m.site(panda.GRIP_SITE).id]
  assert grip[2] > arena.TABLE_TOP_Z + 0.2 and -0.66 < grip[0] < 0.0


def test_inertial_parameters_are_the_published_ones():
  m = scene.make_panda_model("floor", with_box=False)
  for i in range(7):
    body = m.body(f"robot0_link{i + 1}")
    assert body.mass[0] == pytest.approx(panda_params.LINK_MASS[i])
    np.testing.assert_allclose(body.ipos, panda_params.LINK_COM[i], atol=1e-12)
    ixx, iyy, izz, ixy, ixz, iyz = panda_params.LINK_INERTIA[i]
    full = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    # MuJoCo stores principal moments + frame: the trace and eigenvalues are frame invariant.
    np.testing.assert_allclose(np.sort(body.inertia), np.sort(np.linalg.eigvalsh(full)), rtol=1e-6)
  arm_and_hand = sum(m.body_mass[m.body(n).id] for n in panda.LINK_BODIES[1:] + (panda.HAND_BODY,))
  expected = sum(panda_params.LINK_MASS) + panda_params.HAND_MASS
  assert arm_and_hand == pytest.approx(expected)
  # Joint limits in radians (the compiler would otherwise read them as degrees).
  np.testing.assert_allclose(m.jnt_range[:7], panda_params.JOINT_LIMITS, atol=1e-12)
  np.testing.assert_allclose(m.dof_damping[:7], panda_params.ARM_DAMPING)
  np.testing.assert_allclose(m.actuator_ctrlrange[:7, 1], panda_params.TORQUE_LIMITS)


def test_finger_pads_close_to_zero_gap_and_open_to_8cm():
  m = scene.make_panda_model("floor", with_box=False)
  d = mujoco.MjData(m)
  d.qpos[:7] = panda.INIT_ARM_QPOS
  pads = [m.geom(n).id for n in panda.PAD_GEOMS]
  hand = m.body(panda.HAND_BODY).id
  for q, gap in ((0.0, 0.0), (0.04, 0.08)):
    d.qpos[7:9] = (q, -q)
    mujoco.mj_forward(m, d)
    rot = d.xmat[hand].reshape(3, 3)
    # Pad centres in the hand frame: inner faces at +-q along the hand's y axis.
    y = [(rot.T @ (d.geom_xpos[p] - d.xpos[hand]))[1] for p in pads]
    half = m.geom_size[pads[0]][0]  # capsule pads: the radius is the half-thickness
    inner_gap = (y[0] - half) - (y[1] + half)
    assert inner_gap == pytest.approx(gap, abs=1e-9)
    # Pads are centred on the grip site's height along the tool axis.
    z = [(rot.T @ (d.geom_xpos[p] - d.xpos[hand]))[2] for p in pads]
    np.testing.assert_allclose(z, panda_params.GRIP_SITE_Z, atol=1e-9)
  np.testing.assert_allclose(m.geom_friction[pads[0]], panda_params.PAD_FRICTION)


def test_mounted_variant_has_visual_pedestal_only():
  m = scene.make_panda_model("tabletop", with_box=False)
  base = m.body(panda.BASE_BODY).id
  geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == base]
  assert len(geoms) == 1 and m.geom_type[geoms[0]] == mujoco.mjtGeom.mjGEOM_CYLINDER
  assert m.geom_contype[geoms[0]] == 0 and m.geom_conaffinity[geoms[0]] == 0
  # It reaches from the floor to the base.
  assert m.geom_size[geoms[0]][1] * 2 == pytest.approx(0.912)
  floor = scene.make_panda_model("floor", with_box=False)
  assert not any(floor.geom_bodyid[g] == floor.body(panda.BASE_BODY).id for g in range(floor.ngeom))
  with pytest.raises(ValueError, match="above the floor"):
    panda.add_panda(arena.make_arena("floor"), (0, 0, 0), mounted=True)
