"""Minimal scenes: an arena, the Panda and optionally one free box. For tests and benchmarks.

Real tasks are assembled by `mjx_envs.tasks` on the same arena and robot; these scenes exercise the
robot, controller and env framework without any task code.
"""

from __future__ import annotations

import mujoco

from mjx_envs import arena, collision
from mjx_envs.robot import panda

BOX_BODY = "box"
BOX_GEOM = "box_geom"
BOX_HALF = 0.02  # a 4 cm cube: fits the 8 cm gripper opening
BOX_MASS = 0.05  # of the order of LIBERO's bowls (0.058 kg) and plates (0.030 kg)
BOX_RGBA = (0.8, 0.15, 0.1, 1.0)


def box_position(kind: arena.ArenaKind) -> tuple[float, float, float]:
  """Where the box starts: on the support surface, 0.56 m in front of the robot base."""
  (bx, by, _), _, _ = arena.robot_base_pose(kind)
  return (bx + 0.56, by, arena.table_top_z(kind) + BOX_HALF)


def make_panda_spec(kind: arena.ArenaKind = "tabletop", with_box: bool = True) -> mujoco.MjSpec:
  """Arena + Panda (+ a free box of category OBJECT), uncompiled.

  Args:
    kind: arena kind, "tabletop" or "floor".
    with_box: add the free box.

  Returns:
    The scene spec; the box's free joint follows the robot's 9 joints in qpos.
  """
  spec = arena.make_arena(kind)
  pos, quat, mounted = arena.robot_base_pose(kind)
  panda.add_panda(spec, pos, quat, mounted=mounted)
  if with_box:
    body = spec.worldbody.add_body(name=BOX_BODY, pos=list(box_position(kind)))
    body.add_freejoint(name="box_joint")
    geom = body.add_geom(
      name=BOX_GEOM, type=mujoco.mjtGeom.mjGEOM_BOX, size=[BOX_HALF] * 3, rgba=BOX_RGBA,
      mass=BOX_MASS, group=collision.GROUP_VISIBLE,
    )
    collision.apply(geom, collision.Category.OBJECT)
  return spec


def make_panda_model(kind: arena.ArenaKind = "tabletop", with_box: bool = True) -> mujoco.MjModel:
  """Compiled `make_panda_spec`."""
  return make_panda_spec(kind, with_box).compile()
