"""OSC_POSE and gripper: parity with a NumPy port of robosuite, pose tracking, gripper timing."""

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
import numpy as np
import pytest

from mjx_envs import wrappers
from mjx_envs.control import gripper, osc
from mjx_envs.manipulation import ManipulationEnv
from mjx_envs.robot import panda, scene


# ---- a NumPy port of robosuite's OSC_POSE on MuJoCo C quantities (independent of the JAX code)


def _orientation_error_np(desired, current):
  return 0.5 * sum(np.cross(current[:, i], desired[:, i]) for i in range(3))


def _osc_reference(m, d, goal_pos, goal_mat, nominal, sid):
  """robosuite 1.4 OSC (uncoupled, pinv-based) with mj_jacSite / mj_fullM / qfrc_bias, float64."""
  kp, kd = 150.0, 2 * np.sqrt(150.0)
  jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
  mujoco.mj_jacSite(m, d, jp, jr, sid)
  jp, jr = jp[:, :7], jr[:, :7]
  j = np.vstack([jp, jr])
  full = np.zeros((m.nv, m.nv))
  mujoco.mj_fullM(m, d, full)
  mass = full[:7, :7]
  mass_inv = np.linalg.inv(mass)
  qd = d.qvel[:7]
  force = kp * (goal_pos - d.site_xpos[sid]) - kd * jp @ qd
  moment = kp * _orientation_error_np(goal_mat, d.site_xmat[sid].reshape(3, 3)) - kd * jr @ qd
  lam_p = np.linalg.pinv(jp @ mass_inv @ jp.T)
  lam_r = np.linalg.pinv(jr @ mass_inv @ jr.T)
  lam = np.linalg.pinv(j @ mass_inv @ j.T)
  tau = j.T @ np.concatenate([lam_p @ force, lam_r @ moment]) + d.qfrc_bias[:7]
  null = np.eye(7) - (mass_inv @ j.T @ lam) @ j
  tau = tau + null.T @ (mass @ (10 * (nominal - d.qpos[:7]) - 2 * np.sqrt(10) * qd))
  limit = np.array([80.0] * 5 + [12.0] * 2)
  return np.clip(tau, -limit, limit), tau


@pytest.fixture(scope="module")
def model():
  return scene.make_panda_model("tabletop", with_box=True)


def test_osc_torques_match_numpy_robosuite_port(model):
  m = model
  mx = mjx.put_model(m)
  idx = osc.ArmIndices.from_model(m)
  cfg = osc.OscConfig()
  nominal = jnp.asarray(panda.INIT_ARM_QPOS, jnp.float32)
  torques = jax.jit(lambda d, gp, gm: osc.osc_torques(mx, d, gp, gm, nominal, idx, cfg))
  rng = np.random.default_rng(0)
  n_unclipped = 0
  for _ in range(5):
    d = mujoco.MjData(m)
    d.qpos[:7] = panda.INIT_ARM_QPOS + rng.normal(0, 0.3, 7)
    d.qpos[7:9] = panda.INIT_FINGER_QPOS
    d.qvel[:7] = rng.normal(0, 0.5, 7)
    mujoco.mj_forward(m, d)
    action = rng.uniform(-1, 1, 6)
    goal_pos = d.site_xpos[idx.site_id] + 0.05 * action[:3]
    rot = np.zeros(9)
    quat = np.zeros(4)
    norm = np.linalg.norm(action[3:])
    mujoco.mju_axisAngle2Quat(quat, action[3:] / norm, 0.5 * norm)
    mujoco.mju_quat2Mat(rot, quat)
    goal_mat = rot.reshape(3, 3) @ d.site_xmat[idx.site_id].reshape(3, 3)
    ref, raw = _osc_reference(m, d, goal_pos, goal_mat, panda.INIT_ARM_QPOS, idx.site_id)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    got = np.asarray(torques(mjx.put_data(m, d), f32(goal_pos), f32(goal_mat)))
    n_unclipped += int(np.all(np.abs(raw) < [80] * 5 + [12] * 2))
    # float32 JAX vs float64 NumPy through three 3x3/6x6/7x7 inversions: agree to 0.5% of the torque
    # scale (tens of Nm), far below what would distinguish a wrong term (each term is >= 1 Nm here).
    np.testing.assert_allclose(got, ref, atol=5e-3 * np.abs(ref).max() + 1e-3)
  assert n_unclipped >= 1, "no sample exercised the unclipped torque path"


def test_axis_angle_matches_mujoco_and_error_is_small_angle_vector():
  rng = np.random.default_rng(1)
  for _ in range(5):
    v = rng.normal(size=3)
    angle = np.linalg.norm(v)
    quat, mat = np.zeros(4), np.zeros(9)
    mujoco.mju_axisAngle2Quat(quat, v / angle, angle)
    mujoco.mju_quat2Mat(mat, quat)
    got = osc.axis_angle_to_matrix(jnp.asarray(v))
    np.testing.assert_allclose(got, mat.reshape(3, 3), atol=1e-5)
  np.testing.assert_allclose(osc.axis_angle_to_matrix(jnp.zeros(3)), np.eye(3), atol=1e-7)
  # For a small rotation R(w) @ C the error 0.5 sum c_i x d_i is w (to second order in |w|).
  current = np.asarray(osc.axis_angle_to_matrix(jnp.array([0.3, -1.0, 0.5])))
  w = np.array([0.01, -0.02, 0.015])
  desired = np.asarray(osc.axis_angle_to_matrix(jnp.asarray(w))) @ current
  err = osc.orientation_error(jnp.asarray(desired), jnp.asarray(current))
  np.testing.assert_allclose(err, w, atol=1e-5)


def test_compute_goal_clips_and_scales():
  pos, mat = jnp.array([0.1, 0.2, 1.0]), jnp.eye(3)
  action = jnp.array([2.0, -0.5, 0, 0, 0, 3.0])
  goal_pos, goal_mat = osc.compute_goal(pos, mat, action, osc.OscConfig())
  np.testing.assert_allclose(goal_pos, [0.15, 0.175, 1.0], atol=1e-7)  # 2.0 clipped to 1 -> 5 cm
  np.testing.assert_allclose(goal_mat, osc.axis_angle_to_matrix(jnp.array([0, 0, 0.5])), atol=1e-7)


def test_gripper_accumulator_full_swing_is_eight_control_steps():
  accum = jnp.array([1.0, -1.0])  # fully open
  for _ in range(8 * 25 - 1):
    accum = gripper.accumulate(accum, jnp.array(1.0))
  assert float(accum[0]) > -1.0  # one substep short of closed
  accum = gripper.accumulate(accum, jnp.array(1.0))
  np.testing.assert_allclose(accum, [-1.0, 1.0], atol=1e-5)
  np.testing.assert_allclose(gripper.finger_targets(accum), [0.0, 0.0], atol=1e-6)
  np.testing.assert_allclose(gripper.finger_targets(jnp.array([1.0, -1.0])), [0.04, -0.04])
  np.testing.assert_allclose(gripper.accumulate(accum, jnp.array(0.0)), accum)  # 0 holds


# ---- closed-loop tracking with the full env (one compiled rollout shared by the tests below)


def _quat_mul(a, b):  # wxyz
  aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
  bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
  return jnp.stack([
    aw * bw - ax * bx - ay * by - az * bz,
    aw * bx + ax * bw + ay * bz - az * by,
    aw * by - ax * bz + ay * bw + az * bx,
    aw * bz + ax * by - ay * bx + az * bw,
  ], -1)


def _rotvec_between(q_target_xyzw, q_current_xyzw):
  """World-frame axis-angle taking the current orientation to the target."""
  to_wxyz = lambda q: jnp.concatenate([q[..., 3:], q[..., :3]], -1)
  qt, qc = to_wxyz(q_target_xyzw), to_wxyz(q_current_xyzw)
  qe = _quat_mul(qt, qc * jnp.array([1.0, -1.0, -1.0, -1.0]))
  qe = jnp.where(qe[..., :1] < 0, -qe, qe)  # shortest way round
  v = qe[..., 1:]
  s = jnp.linalg.norm(v, axis=-1, keepdims=True)
  angle = 2 * jnp.arctan2(s, qe[..., :1])
  return v / jnp.maximum(s, 1e-9) * angle


def _angle_deg(q1, q2):
  return np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(q1 * q2, -1)), 0, 1)))


N_STEPS = 40


@pytest.fixture(scope="module")
def tracking_rollout():
  """Three worlds from different joint starts servo to a pose 15-20 cm and 20 deg away.

  The policy is a plain proportional pose servo on the observations, clipped to the action box; the
  gripper opens for 12 steps, then closes. The scene has no box and every target stays above the
  table, so nothing but the controller shapes the motion. Returns targets and per-step observations.
  """
  env = ManipulationEnv(scene.make_panda_model("tabletop", with_box=False), render_cameras=())
  benv = wrappers.VmapWrapper(env)
  starts = np.stack([
    env._initial_qpos(None),
    np.asarray(env._initial_qpos(None)),
    np.asarray(env._initial_qpos(None)),
  ]).astype(np.float32)
  starts[1, :7] += np.array([0.3, -0.2, 0.2, 0.3, -0.2, -0.3, 0.4])
  starts[2, :7] += np.array([-0.4, 0.2, -0.1, -0.3, 0.3, 0.2, -0.5])
  reset = jax.jit(jax.vmap(env.reset_to))
  state0 = reset(jnp.asarray(starts), jax.random.split(jax.random.PRNGKey(0), 3))
  offsets = jnp.array([[0.10, -0.10, -0.10], [-0.08, 0.12, 0.08], [0.12, 0.10, 0.05]])
  target_pos = state0.obs["eef_pos"] + offsets
  twist = jnp.array([[0.0, 0.0, 0.35], [0.2, 0.0, -0.25], [-0.15, 0.2, 0.1]])  # ~20 deg each
  to_xyzw = lambda q: jnp.concatenate([q[..., 1:], q[..., :1]], -1)
  to_wxyz = lambda q: jnp.concatenate([q[..., 3:], q[..., :3]], -1)
  half = 0.5 * jnp.linalg.norm(twist, axis=-1, keepdims=True)
  dq = jnp.concatenate([jnp.cos(half), jnp.sin(half) * twist / (2 * half)], -1)
  target_quat = to_xyzw(_quat_mul(dq, to_wxyz(state0.obs["eef_quat"])))
  grip = jnp.where(jnp.arange(N_STEPS) < 12, -1.0, 1.0)

  @jax.jit
  def rollout(state):
    def body(state, g):
      obs = state.obs
      a_pos = jnp.clip((target_pos - obs["eef_pos"]) / 0.05, -1, 1)
      a_rot = jnp.clip(_rotvec_between(target_quat, obs["eef_quat"]) / 0.5, -1, 1)
      action = jnp.concatenate([a_pos, a_rot, jnp.full((3, 1), g)], -1)
      state = benv.step(state, action)
      return state, (state.obs["eef_pos"], state.obs["eef_quat"], state.obs["gripper_qpos"])

    return jax.lax.scan(body, state, grip)

  final, (pos, quat, fingers) = rollout(state0)
  return dict(
    final=final, pos=np.asarray(pos), quat=np.asarray(quat), fingers=np.asarray(fingers),
    target_pos=np.asarray(target_pos), target_quat=np.asarray(target_quat),
  )


def test_controller_reaches_target_pose_within_1cm_and_3deg(tracking_rollout):
  r = tracking_rollout
  pos_err = np.linalg.norm(r["pos"] - r["target_pos"][None], axis=-1)  # [T, 3 worlds]
  ang_err = _angle_deg(r["quat"], r["target_quat"][None])
  print("final position error [m]:", pos_err[-1], "orientation error [deg]:", ang_err[-1])
  # Issue requirement: within 1 cm; orientation "within a few degrees" -> 3 deg.
  assert np.all(pos_err[-1] < 0.01), pos_err[-1]
  assert np.all(ang_err[-1] < 3.0), ang_err[-1]
  # ... and it gets there, not just passes through: the last 10 steps all stay inside.
  assert np.all(pos_err[-10:] < 0.01) and np.all(ang_err[-10:] < 3.0)
  # It actually moved (targets were 15-20 cm and ~20 deg away).
  assert np.all(pos_err[0] > 0.08) and np.all(ang_err[0] > 5.0)


def test_gripper_opens_and_closes_in_about_8_control_steps(tracking_rollout):
  f = tracking_rollout["fingers"]  # [T, 3, 2]
  width = f[..., 0] - f[..., 1]
  # Opening from the half-open start: the accumulator saturates after 4 steps and the servo settles
  # within ~1 mm of the 8 cm stroke (LIBERO observes +-0.0387) by step 10.
  assert np.all(width[9] > 0.076) and np.all(width[11] < 0.0805)
  # Closing from open starts at step 12: a full swing takes 8 steps, with the fingers (nothing
  # between them) nearly shut by step 12 + 10.
  assert np.all(width[12 + 3] > 0.04)  # not instantaneous
  assert np.all(width[12 + 9] < 0.01)
  # Both fingers move symmetrically (each has its own servo).
  np.testing.assert_allclose(f[..., 0], -f[..., 1], atol=5e-4)
