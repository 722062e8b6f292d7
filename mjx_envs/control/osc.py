"""LIBERO's OSC_POSE operational-space controller in JAX (robosuite 1.4 `controllers/osc.py`).

Facts from `shared/specs/libero.md` section 5.1:
  * the 6-D arm action in [-1, 1] scales to a position delta of +-0.05 m and an axis-angle delta of
    +-0.5 rad, both in the world (base) frame;
  * the goal is set once per control step from the *current* grip-site pose:
    `goal_pos = p + dp`, `goal_R = R(dr) @ R` (the rotation delta applied on the left);
  * every 2 ms substep: `F = kp e_p - kd v`, `M = kp e_r - kd w` with kp = 150 and kd = 2 sqrt(kp)
    (damping ratio 1); position and orientation are decoupled through their own operational-space
    inertias `Lambda_pos = (J_p M^-1 J_p^T)^-1`, `Lambda_ori = (J_r M^-1 J_r^T)^-1`;
    `tau = J_p^T Lambda_pos F + J_r^T Lambda_ori M + qfrc_bias`;
  * a nullspace PD toward the nominal joints (joint kp 10, kv 2 sqrt(10)), premultiplied by the arm
    mass matrix and projected with `N = I - Jbar J`, `Jbar = M^-1 J^T Lambda`,
    `Lambda = (J M^-1 J^T)^-1`;
  * torques are clipped to the motor ranges.

robosuite inverts the operational-space matrices with `np.linalg.pinv`; away from singularities that
is the plain inverse, which we compute with a Cholesky solve (the matrices are symmetric positive
definite and tiny, and batched Cholesky is much cheaper than batched SVD on a GPU). A 1e-8 jitter on
the diagonal keeps the factorisation finite at exact singularities. It is far below the smallest
eigenvalues of `J M^-1 J^T` we measured (near LIBERO's start pose: 9e-3 position, 6.5e-4 full 6x6;
over 1,000 uniformly random joint configurations: 1.6e-4 and 1.2e-6), so it does not change the
result elsewhere.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
import numpy as np

from mjx_envs.robot import panda


@dataclasses.dataclass(frozen=True)
class OscConfig:
  """OSC_POSE gains and action scaling (robosuite `osc_pose.json`, identical in 1.4.0 and 1.4.1)."""

  # Task-space stiffness on all six axes [1/s^2 after the Lambda scaling].
  kp: float = 150.0
  # kd = 2 * damping_ratio * sqrt(kp): critical damping.
  damping_ratio: float = 1.0
  # Joint-space stiffness of the nullspace posture term; kv = 2 sqrt(nullspace_kp).
  nullspace_kp: float = 10.0
  # Action [-1, 1] -> position delta [m] and axis-angle delta [rad] per control step.
  max_dpos: float = 0.05
  max_drot: float = 0.5
  # Diagonal jitter of the operational-space inertia inverses before Cholesky (see module doc).
  jitter: float = 1e-8


@dataclasses.dataclass(frozen=True)
class ArmIndices:
  """Static model addresses the controller needs, looked up once from the compiled model."""

  qpos_adr: np.ndarray  # [7] qpos addresses of the arm joints
  dof_adr: np.ndarray  # [7] dof (qvel) addresses of the arm joints
  actuator_ids: np.ndarray  # [7] the torque motors, in joint order
  finger_qpos_adr: np.ndarray  # [2]
  finger_actuator_ids: np.ndarray  # [2]
  site_id: int  # gripper0_grip_site
  site_body: int  # body the grip site is attached to (the hand)
  hand_body: int  # robot0_right_hand, whose orientation is the eef_quat observation
  torque_limit: np.ndarray  # [7] symmetric motor limits [Nm]

  @classmethod
  def from_model(cls, model: mujoco.MjModel) -> "ArmIndices":
    """Looks up the Panda's names (fixed by `mjx_envs.robot.panda`) in a compiled model.

    Raises:
      KeyError: naming the first Panda element missing from the model.
    """

    def lookup(kind: mujoco.mjtObj, name: str) -> int:
      idx = mujoco.mj_name2id(model, kind, name)
      if idx < 0:
        raise KeyError(f"model has no {kind.name.removeprefix('mjOBJ_').lower()} named {name!r}")
      return idx

    joints = [lookup(mujoco.mjtObj.mjOBJ_JOINT, n) for n in panda.ARM_JOINTS]
    fingers = [lookup(mujoco.mjtObj.mjOBJ_JOINT, n) for n in panda.FINGER_JOINTS]
    acts = [lookup(mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in panda.ARM_ACTUATORS]
    finger_acts = [lookup(mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in panda.FINGER_ACTUATORS]
    site = lookup(mujoco.mjtObj.mjOBJ_SITE, panda.GRIP_SITE)
    return cls(
      qpos_adr=np.asarray(model.jnt_qposadr[joints]),
      dof_adr=np.asarray(model.jnt_dofadr[joints]),
      actuator_ids=np.asarray(acts),
      finger_qpos_adr=np.asarray(model.jnt_qposadr[fingers]),
      finger_actuator_ids=np.asarray(finger_acts),
      site_id=site,
      site_body=int(model.site_bodyid[site]),
      hand_body=lookup(mujoco.mjtObj.mjOBJ_BODY, panda.HAND_BODY),
      torque_limit=np.asarray(model.actuator_ctrlrange[acts, 1]),
    )


def axis_angle_to_matrix(rotvec: jax.Array) -> jax.Array:
  """Rodrigues' formula, safe at zero.

  Args:
    rotvec: [3] axis * angle [rad].

  Returns:
    [3, 3] rotation matrix.
  """
  theta2 = jnp.dot(rotvec, rotvec)
  theta = jnp.sqrt(jnp.maximum(theta2, 1e-30))
  small = theta2 < 1e-12
  # sin(t)/t and (1-cos(t))/t^2, with their Taylor limits near zero.
  a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
  b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / jnp.maximum(theta2, 1e-30))
  x, y, z = rotvec
  k = jnp.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
  return jnp.eye(3) + a * k + b * (k @ k)


def orientation_error(desired: jax.Array, current: jax.Array) -> jax.Array:
  """robosuite's `orientation_error`: 0.5 * sum_i current[:, i] x desired[:, i].

  Args:
    desired: [3, 3] goal rotation.
    current: [3, 3] current rotation.

  Returns:
    [3] world-frame rotation error (equals axis * sin(angle) for small errors).
  """
  return 0.5 * jnp.sum(jnp.cross(current.T, desired.T), axis=0)


def compute_goal(
  site_pos: jax.Array, site_mat: jax.Array, arm_action: jax.Array, cfg: OscConfig
) -> tuple[jax.Array, jax.Array]:
  """Goal pose of one control step, relative to the current grip-site pose.

  Args:
    site_pos: [3] grip-site world position.
    site_mat: [3, 3] grip-site world rotation.
    arm_action: [6] action in [-1, 1] (clipped here): dx, dy, dz, drx, dry, drz.
    cfg: controller config.

  Returns:
    `(goal_pos [3], goal_mat [3, 3])`.
  """
  a = jnp.clip(arm_action, -1.0, 1.0)
  goal_pos = site_pos + cfg.max_dpos * a[:3]
  goal_mat = axis_angle_to_matrix(cfg.max_drot * a[3:6]) @ site_mat
  return goal_pos, goal_mat


def _spd_inverse(a: jax.Array, jitter: float) -> jax.Array:
  eye = jnp.eye(a.shape[-1], dtype=a.dtype)
  factor = jax.scipy.linalg.cho_factor(a + jitter * eye)
  return jax.scipy.linalg.cho_solve(factor, eye)


def osc_torques(
  m: mjx.Model,
  d: mjx.Data,
  goal_pos: jax.Array,
  goal_mat: jax.Array,
  nominal_qpos: jax.Array,
  idx: ArmIndices,
  cfg: OscConfig,
) -> jax.Array:
  """Arm torques of one physics substep.

  `d` must hold position- and velocity-stage quantities of its current qpos/qvel (site poses,
  `cdof`, mass matrix, `qfrc_bias`), which `control.stepping.step` guarantees.

  Args:
    m: the MJX model.
    d: the MJX data of one world.
    goal_pos: [3] goal grip-site position (from `compute_goal`).
    goal_mat: [3, 3] goal grip-site rotation.
    nominal_qpos: [7] posture the nullspace term pulls toward (LIBERO: the nominal init joints).
    idx: static model addresses.
    cfg: controller config.

  Returns:
    [7] motor torques [Nm], clipped to the motor ranges.
  """
  dofs = idx.dof_adr
  pos = d.site_xpos[idx.site_id]
  mat = d.site_xmat[idx.site_id]
  jacp, jacr = mjx.jac(m, d, pos, idx.site_body)  # [nv, 3] each
  j_pos = jacp[dofs].T  # [3, 7]
  j_ori = jacr[dofs].T  # [3, 7]
  j_full = jnp.concatenate([j_pos, j_ori], axis=0)  # [6, 7]
  mass = mjx.full_m(m, d)[jnp.ix_(dofs, dofs)]  # [7, 7]
  qvel = d.qvel[dofs]
  qpos = d.qpos[idx.qpos_adr]

  kd = 2.0 * cfg.damping_ratio * math.sqrt(cfg.kp)
  force = cfg.kp * (goal_pos - pos) - kd * (j_pos @ qvel)
  moment = cfg.kp * orientation_error(goal_mat, mat) - kd * (j_ori @ qvel)

  mass_inv = _spd_inverse(mass, 0.0)
  lambda_pos = _spd_inverse(j_pos @ mass_inv @ j_pos.T, cfg.jitter)
  lambda_ori = _spd_inverse(j_ori @ mass_inv @ j_ori.T, cfg.jitter)
  lambda_full = _spd_inverse(j_full @ mass_inv @ j_full.T, cfg.jitter)

  tau = j_pos.T @ (lambda_pos @ force) + j_ori.T @ (lambda_ori @ moment)
  tau = tau + d.qfrc_bias[dofs]

  # Nullspace posture term: only the part that does not disturb the end effector reaches the arm.
  j_bar = mass_inv @ j_full.T @ lambda_full  # [7, 6]
  nullspace = jnp.eye(7) - j_bar @ j_full
  kv = 2.0 * math.sqrt(cfg.nullspace_kp)
  posture = mass @ (cfg.nullspace_kp * (nominal_qpos - qpos) - kv * qvel)
  tau = tau + nullspace.T @ posture

  limit = jnp.asarray(idx.torque_limit)
  return jnp.clip(tau, -limit, limit)
