"""`TaskSpec`: the static facts of one pick-and-place goal predicate that the expert reads."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from mjx_envs.experts import grasps, obstacles
from mjx_envs.robot import panda
from mjx_envs.tasks import libero_env


@dataclasses.dataclass(frozen=True)
class TaskSpec:
  """Static facts of one pick-and-place goal predicate, taken from the env."""

  obj: str  # object to move
  relation: str  # "On" or "In"
  target: str  # target object name, or the goal site name
  target_is_object: bool
  grasp: grasps.GraspSet
  target_top: float  # collision top of the target object above its origin (On object)
  obstacles: obstacles.ObstacleTable  # the other objects and the fixtures' parts
  shoulder: tuple[float, float, float]  # world position of the Panda's joint 2 (fixed)
  # Observation keys `privileged/<target_key>_pos` / `_size` holding the place target: the first
  # goal's `goal_target`, or `goal<i>_target` for goal predicate i (`LiberoTaskEnv`).
  target_key: str = "goal_target"
  # World offset [3] from the target site's centre to where `On` wants the object's origin, for a
  # tilted site (`site_band_offset`); zeros for a level site or an object target.
  band_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
  obj_radius: float = 0.0  # the moved object's base radius (`ObjectModel.radius`) [m]


# `On(object, site)` of a tilted site: aim the object's origin this far along the predicate's band
# axis from the site centre (the band runs from the site's half-height to 0.10 m above it).
TILTED_SITE_DEPTH = 0.03  # m


def site_band_offset(scene, site: str) -> tuple[float, float, float]:
  """Where `On(object, site)` wants the object's origin, as a world offset from the site centre.

  LIBERO (and `tasks.predicates`) tests `R (x - p)` against the site box, R the site's
  world-from-site matrix, not its inverse: the height band lies along the world vector `R[2, :]`,
  which fixture yaw (a rotation about z applied before the site's own) leaves unchanged, so it is
  read once from the compiled model. For a level site that vector is vertical and the offset is
  zero (the site centre is the target, as before). The wine rack's `top_region` is tilted 62.5
  degrees: its band runs up the shelf from the lip. An upright bottle aimed at the site centre
  stands on the lip's top with its base 1.3 mm inside the band's 22 mm half-width; aimed here it
  stands on the shelf ~17 mm inside (LIBERO-Goal task 9: 24/24 either way once the bottle no
  longer swings, `scripted`'s pendulum carry; the margin is what this buys).
  """
  m = scene.mj_model
  d = mujoco.MjData(m)
  mujoco.mj_kinematics(m, d)
  axis = np.asarray(d.site_xmat[scene.sites[site].site_id], np.float64).reshape(3, 3)[2]
  if abs(axis[2]) > 0.999:
    return (0.0, 0.0, 0.0)
  return tuple(float(x) for x in TILTED_SITE_DEPTH * axis)


def shoulder_position(scene) -> tuple[float, float, float]:
  """World position of the Panda's joint 2: it sits on joint 1's axis, so it never moves."""
  m = scene.mj_model
  d = mujoco.MjData(m)
  mujoco.mj_kinematics(m, d)
  pos = d.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, panda.LINK_BODIES[2])]
  return tuple(float(x) for x in pos)


def task_spec(env, goal_index: int | None = None) -> TaskSpec:
  """Reads one `On`/`In` goal predicate and the object shapes of a `LiberoTaskEnv`.

  Args:
    env: a `LiberoTaskEnv` (or anything with `.problem` / `.scene`).
    goal_index: which goal predicate to serve. None: the goal must be exactly one predicate (the
      single-stage expert); an int: predicate `goal_index` of a multi-predicate goal, whose target
      the expert then reads from `privileged/goal<i>_target_pos` (multi-stage experts).

  Raises:
    ValueError: the chosen predicate is not `On`/`In` of a movable object, or (goal_index None)
      the goal has more than one predicate; the message names the task file.
  """
  problem, scene = env.problem, env.scene
  goal = problem.goal
  if goal_index is None:
    if len(goal) > 1:
      raise ValueError(f"{problem.source}: the scripted expert handles one goal predicate, got "
                       f"{len(goal)}")
    index, key = 0, "goal_target"
  else:
    if not 0 <= goal_index < len(goal):
      raise ValueError(f"{problem.source}: goal_index {goal_index} out of range: the goal has "
                       f"{len(goal)} predicate(s)")
    index, key = goal_index, libero_env.goal_target_key(len(goal), goal_index)
  if not goal or goal[index].name not in ("On", "In") or len(goal[index].args) != 2:
    raise ValueError(f"{problem.source}: the scripted expert needs a goal (On|In <object> "
                     f"<target>), got {[(p.name, p.args) for p in goal]}")
  relation, (obj, target) = goal[index].name, goal[index].args
  models = scene.object_models
  if obj not in models or not models[obj].movable:
    raise ValueError(f"{problem.source}: goal object {obj!r} is not a movable object")
  target_is_object = target in models
  if relation == "In" and target_is_object:
    raise ValueError(f"{problem.source}: In({obj}, {target}) needs a region site as target")
  target_top = grasps.collision_extent(models[target])[1] if target_is_object else 0.0
  band = (0.0, 0.0, 0.0)
  if relation == "On" and not target_is_object:
    band = site_band_offset(scene, target)
  return TaskSpec(
    obj=obj, relation=relation, target=target, target_is_object=target_is_object,
    grasp=grasps.grasp_set(models[obj]), target_top=target_top,
    obstacles=obstacles.ObstacleTable.from_scene(scene, obj),
    shoulder=shoulder_position(scene), target_key=key, band_offset=band,
    obj_radius=float(models[obj].radius))
