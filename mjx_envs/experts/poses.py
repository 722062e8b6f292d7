"""Hand-pose arithmetic of the scripted expert: xyzw quaternions, grasp orientations, errors."""

from __future__ import annotations

import jax.numpy as jnp

from mjx_envs.experts import grasps


def quat_mul(a, b):
  """Hamilton product of xyzw quaternions."""
  ax, ay, az, aw = a[0], a[1], a[2], a[3]
  bx, by, bz, bw = b[0], b[1], b[2], b[3]
  return jnp.stack([
    aw * bx + ax * bw + ay * bz - az * by,
    aw * by - ax * bz + ay * bw + az * bx,
    aw * bz + ax * by - ay * bx + az * bw,
    aw * bw - ax * bx - ay * by - az * bz,
  ])


def down_quat(yaw):
  """xyzw quaternion of `Rz(yaw) diag(1, -1, -1)`: hand pointing down, turned by `yaw`."""
  # diag(1, -1, -1) is a half turn about x: (1, 0, 0, 0) xyzw; Rz(yaw) first in the product.
  rz = jnp.stack([0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2), jnp.cos(yaw / 2)])
  return quat_mul(rz, jnp.array([1.0, 0.0, 0.0, 0.0]))


def grasp_quat(yaw, axis_angle, tilt):
  """xyzw quaternion of the hand for a grasp: `down_quat(yaw)` tilted by `tilt` about the
  horizontal axis perpendicular to the finger direction `axis_angle`, so the tool axis leans the
  way the pinched wall does (`grasps.GraspSet.tilts`)."""
  u = jnp.stack([jnp.cos(axis_angle), jnp.sin(axis_angle), 0.0 * axis_angle])
  t = jnp.stack([-u[1], u[0], 0.0 * axis_angle])  # z x u: rotating -z about it by +tilt gives -a
  q_tilt = jnp.concatenate([jnp.sin(tilt / 2) * t, jnp.cos(tilt / 2)[None]])
  return quat_mul(q_tilt, down_quat(yaw))


def rotation_error(desired, current):
  """World-frame rotation vector taking `current` to `desired` (xyzw quaternions) [3]."""
  conj = current * jnp.array([-1.0, -1.0, -1.0, 1.0])
  q = quat_mul(desired, conj)
  q = jnp.where(q[3] < 0, -q, q)  # shortest way round
  v = q[:3]
  s = jnp.linalg.norm(v)
  angle = 2.0 * jnp.arctan2(s, q[3])
  return jnp.where(s > 1e-9, v / jnp.maximum(s, 1e-9) * angle, 2.0 * v)


def hand_yaw(eef_quat):
  rot = grasps.quat_xyzw_to_mat(eef_quat)
  return jnp.arctan2(rot[1, 0], rot[0, 0])


def cap_norm(v, cap):
  n = jnp.linalg.norm(v)
  return v * jnp.minimum(1.0, cap / jnp.maximum(n, 1e-9))
