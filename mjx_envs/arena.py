"""LIBERO's arenas: tabletop, floor, living room and study (`Libero_*_Manipulation` classes).

`make_arena(kind)` returns a fresh `mujoco.MjSpec` holding the physics options, one directional
light, a floor plane, the table (every kind but the floor) and the `agentview` camera; then
`robot.panda.add_panda` places the robot at `robot_base_pose(kind)` and the task code adds fixtures
and objects.

Geometry and cameras follow `shared/specs/libero.md` section 2: the tabletop's table is
1.0 x 1.2 x 0.05 m with its top surface at z = 0.90 (body `table` at the box centre z = 0.875, the
frame LIBERO's table-region sites are placed from), robot base at (-0.66, 0, 0.912), mounted; the
floor arena has no table and the robot stands on the ground at (-0.6, 0, 0); the living room's table
is 0.70 x 1.6 x 0.024 m with its top at 0.41 (robot unmounted at (-0.51, 0, 0.42)), the study's is
the tabletop's table centred at x = -0.2 with its top at 0.867 (robot mounted at (-0.75, 0, 0.912)).
All table arenas name their table body `table`. agentview poses (world
frame, wxyz) and fovy 45 are LIBERO's, so images are framed the same way.

Physics options. Candidates were compared on the Panda + box scene (`robot.scene`) with a scripted
reach, grasp and 15 cm lift; every set lifted the box. Per-step times at B=1 on the shared 2-core
CPU were 17-24 ms for all sets, inside run-to-run noise, so the choice rests on behaviour:

  | option set                                         | finger gap on a 4 cm box |
  |----------------------------------------------------|--------------------------|
  | Euler, eulerdamp off, Newton 4/8, pyramidal        | 2.0 cm (pads 1 cm deep)  |
  | same + eulerdamp on                                | identical trajectory     |
  | implicitfast                                       | identical to 1e-4        |
  | Euler, eulerdamp off, Newton 4/8, elliptic, ir 20  | 3.6 cm (pads 2 mm deep)  |
  | same + eulerdamp on, Newton 8/8 (chosen)           | identical to 1e-3        |
  | same + eulerdamp on, Newton 100/50                 | identical to 1e-4        |

  Chosen:
  * timestep 0.002 s, so one 20 Hz control step is 25 substeps, as robosuite;
  * Euler integrator with implicit joint damping (eulerdamp, MuJoCo's and robosuite's default). On
    the robot alone it changes nothing (the stiffest damped dof, a finger with damping 100 and
    armature 1, has dt * b / m = 0.2), but fixtures such as drawers (damping 50) on light bodies
    would go unstable with explicit damping once dt * b / m > 2, and it costs one extra
    mass-matrix factorisation per substep, within timing noise here;
  * Newton solver, at most 8 iterations and 8 line-search iterations; it stops earlier once the
    cost improvement falls below the tolerance. The grasp needs up to 5 Newton iterations with
    elliptic cones (3 with pyramidal; counted with C MuJoCo's `solver_niter` on the same scene).
    A cap of 4 was enough for MJX in the table above, but C MuJoCo with the same cap ejected the
    box, so 4 leaves no margin; 100/50 iterations change nothing measurable;
  * elliptic friction cones with impratio 20, as robosuite: with pyramidal cones the high pad
    friction (2) softens the normal direction and the pads sink 1 cm into a grasped object;
  * after each Newton solve, up to 32 conjugate-gradient iterations warm-started at its answer
    (`ManipulationConfig.solver_polish_iterations`, `control.stepping.solve`). This is not a
    MuJoCo option but the env's stepping: MJX-JAX's float32 Newton line search can stall in a
    crowded contact scene (LIBERO-10's nine groceries in a basket scene), stop "converged" with
    wrong contact forces and kick untouched objects until the scene goes NaN. With the polish
    the LIBERO-10 basket tasks 0, 1 and 7 went from 0/4, 0/4, 2/4 to 4/4 each (CPU, states 0-3).
    A polish of 8 iterations also fixed task 0 but left task 1 at 1/4. Cost on the CPU (8 worlds,
    random actions): 35 -> 21 control steps/s on LIBERO-10 task 0, 48 -> 32 on LIBERO-Spatial
    task 0; `solver_polish_iterations=0` restores MJX's Newton alone;
  * fluid forces off (LIBERO sets air density/viscosity; negligible at these speeds).
"""

from __future__ import annotations

import math
from typing import Literal

import mujoco
import numpy as np

from mjx_envs import collision

ArenaKind = Literal["tabletop", "floor", "living_room", "study"]
KINDS: tuple[str, ...] = ("tabletop", "floor", "living_room", "study")

TIMESTEP = 0.002

TABLE_SIZE = (1.0, 1.2, 0.05)  # full size [m], libero.md section 2
TABLE_TOP_Z = 0.90
TABLE_BODY = "table"
TABLE_GEOM = "table_top"
FLOOR_GEOM = "floor"
AGENTVIEW = "agentview"
AGENTVIEW_FOVY = 45.0

_ROBOT_BASE = {
  "tabletop": ((-0.66, 0.0, 0.912), (1.0, 0.0, 0.0, 0.0), True),
  "floor": ((-0.6, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), False),
  # LIBERO-10/90 scenes (libero.md section 2): the living room's robot stands without a mount at
  # the height of its low table; the study's is mounted behind a table shifted 0.2 m towards it.
  "living_room": ((-0.51, 0.0, 0.42), (1.0, 0.0, 0.0, 0.0), False),
  "study": ((-0.75, 0.0, 0.912), (1.0, 0.0, 0.0, 0.0), True),
}
_AGENTVIEW = {
  "tabletop": ((0.6586, 0.0, 1.6104), (0.638, 0.305, 0.305, 0.638)),
  "floor": ((0.8966, 0.0, 0.65), (0.618, 0.343, 0.343, 0.618)),
  "living_room": ((0.6066, 0.0, 0.96), (0.618, 0.343, 0.343, 0.618)),
  "study": ((0.4586, 0.0, 1.6104), (0.638, 0.305, 0.305, 0.638)),
}
# Table of each table arena: full size [m] and the centre of its top surface (libero.md section 2,
# robosuite's `table_full_size` / `table_offset`). The kitchen scenes use the tabletop arena.
_TABLES = {
  "tabletop": (TABLE_SIZE, (0.0, 0.0, TABLE_TOP_Z)),
  "living_room": ((0.70, 1.6, 0.024), (0.0, 0.0, 0.41)),
  "study": ((1.0, 1.2, 0.05), (-0.2, 0.0, 0.867)),
}

TABLE_RGBA = (0.70, 0.55, 0.40, 1.0)
LEG_RGBA = (0.35, 0.30, 0.26, 1.0)
FLOOR_RGBA = (0.50, 0.50, 0.52, 1.0)
# One directional light from above and slightly in front of the robot, so shadows fall back-left
# and stay visible from agentview.
LIGHT_DIR = (-0.25, 0.15, -1.0)


def _check_kind(kind: str) -> None:
  if kind not in _ROBOT_BASE:
    raise ValueError(f"unknown arena kind {kind!r}; expected one of {KINDS}")


def has_table(kind: ArenaKind) -> bool:
  """Whether objects rest on a table (every arena but the floor)."""
  _check_kind(kind)
  return kind in _TABLES


def robot_base_pose(kind: ArenaKind) -> tuple[tuple[float, ...], tuple[float, ...], bool]:
  """Where LIBERO puts the robot in this arena.

  Args:
    kind: one of `KINDS`.

  Returns:
    `(pos, quat_wxyz, mounted)`: pass them to `mjx_envs.robot.panda.add_panda`.

  Raises:
    ValueError: for an unknown kind.
  """
  _check_kind(kind)
  return _ROBOT_BASE[kind]


def agentview_pose(kind: ArenaKind) -> tuple[tuple[float, ...], tuple[float, ...]]:
  """agentview camera world position and unit quaternion (wxyz) for this arena."""
  _check_kind(kind)
  pos, quat = _AGENTVIEW[kind]
  quat = np.asarray(quat) / np.linalg.norm(quat)
  return pos, tuple(float(x) for x in quat)


def set_physics_options(spec: mujoco.MjSpec) -> None:
  """Writes the simulation options documented in the module docstring into `spec`."""
  opt = spec.option
  opt.timestep = TIMESTEP
  opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
  opt.disableflags = int(opt.disableflags) & ~int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
  opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
  opt.iterations = 8
  opt.ls_iterations = 8
  opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
  opt.impratio = 20.0
  opt.density = 0.0
  opt.viscosity = 0.0


def make_arena(kind: ArenaKind) -> mujoco.MjSpec:
  """Builds an arena spec: options, light, floor, (table), agentview camera.

  Args:
    kind: "tabletop" (table + mounted robot, LIBERO-Spatial/Goal and the kitchen scenes), "floor"
      (robot on the ground, LIBERO-Object), "living_room" (low 0.70 x 1.6 m table, robot without
      a mount) or "study" (the tabletop's table shifted to x = -0.2, top at 0.867 m).

  Returns:
    A new, uncompiled `mujoco.MjSpec`.

  Raises:
    ValueError: for an unknown kind.
  """
  _check_kind(kind)
  spec = mujoco.MjSpec()
  spec.modelname = f"libero_{kind}"
  spec.compiler.degree = False  # every angle in mjx_envs is in radians
  set_physics_options(spec)
  # The offscreen buffer matters only for mujoco.Renderer debugging at 256^2.
  spec.visual.global_.offwidth = 640
  spec.visual.global_.offheight = 480
  world = spec.worldbody

  world.add_light(
    name="sun", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, pos=[0, 0, 3],
    dir=list(np.asarray(LIGHT_DIR) / np.linalg.norm(LIGHT_DIR)), diffuse=[0.8, 0.8, 0.8],
    ambient=[0.3, 0.3, 0.3], castshadow=True,
  )
  floor = world.add_geom(
    name=FLOOR_GEOM, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3.0, 3.0, 0.05], rgba=FLOOR_RGBA,
    group=collision.GROUP_VISIBLE,
  )
  # Under a table the gripper cannot reach the floor (shoulder 1.25 m up, reach 0.86 m; in the
  # living room 0.75 m up, and the table is in the way): only objects that fall off need it, which
  # saves three gripper pairs.
  floor_category = collision.Category.FLOOR if has_table(kind) else collision.Category.STATIC
  collision.apply(floor, floor_category)

  if has_table(kind):
    size, (tx, ty, top_z) = _TABLES[kind]
    lx, ly, lz = (s / 2 for s in size)
    table = world.add_body(name=TABLE_BODY, pos=[tx, ty, top_z - lz])
    top = table.add_geom(
      name=TABLE_GEOM, type=mujoco.mjtGeom.mjGEOM_BOX, size=[lx, ly, lz], rgba=TABLE_RGBA,
      group=collision.GROUP_VISIBLE, friction=[1.0, 0.005, 1e-4],
    )
    collision.apply(top, collision.Category.STATIC)
    # Visual legs from the floor to the underside of the top.
    leg_half = (top_z - 2 * lz) / 2
    for sx in (-1, 1):
      for sy in (-1, 1):
        leg = table.add_geom(
          type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.025, leg_half, 0],
          pos=[sx * (lx - 0.1), sy * (ly - 0.1), -lz - leg_half], rgba=LEG_RGBA,
          group=collision.GROUP_VISIBLE,
        )
        collision.apply(leg, collision.Category.VISUAL)

  pos, quat = agentview_pose(kind)
  world.add_camera(name=AGENTVIEW, pos=list(pos), quat=list(quat), fovy=AGENTVIEW_FOVY)
  return spec


def workspace_offset(kind: ArenaKind) -> tuple[float, float]:
  """World xy that the arena's BDDL region ranges are measured from [m].

  LIBERO's problem classes pass their table offset as `workspace_offset`: the table-zone sites
  (`_load_sites_in_arena`) and the placement samplers (`reference_pos`) both add it to a region's
  `(x_min, y_min, x_max, y_max)`. Only the study table is off the origin (-0.2, 0); the floor
  arena has no table and an offset of zero.
  """
  _check_kind(kind)
  return tuple(_TABLES[kind][1][:2]) if has_table(kind) else (0.0, 0.0)


def table_top_z(kind: ArenaKind) -> float:
  """Height of the surface objects rest on: the table top, or the floor (0)."""
  _check_kind(kind)
  return _TABLES[kind][1][2] if has_table(kind) else 0.0


def agentview_pitch_deg(kind: ArenaKind) -> float:
  """Pitch of the agentview optical axis below horizontal, derived from its quaternion [deg]."""
  _, q = agentview_pose(kind)
  mat = np.zeros(9)
  mujoco.mju_quat2Mat(mat, np.asarray(q))
  forward = -mat.reshape(3, 3)[:, 2]  # cameras look along their -z
  return math.degrees(math.asin(-forward[2]))
