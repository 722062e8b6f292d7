"""`TaskSpec`: the static facts of a pick-and-place goal that the expert reads from an env."""

from __future__ import annotations

import dataclasses

import mujoco

from mjx_envs.experts import grasps, obstacles
from mjx_envs.robot import panda


@dataclasses.dataclass(frozen=True)
class TaskSpec:
  """Static facts of one pick-and-place goal, taken from the env."""

  obj: str  # object to move
  relation: str  # "On" or "In"
  target: str  # target object name, or the goal site name
  target_is_object: bool
  grasp: grasps.GraspSet
  target_top: float  # collision top of the target object above its origin (On object)
  obstacles: obstacles.ObstacleTable  # the other objects and the fixtures' parts
  shoulder: tuple[float, float, float]  # world position of the Panda's joint 2 (fixed)


def task_spec(env) -> TaskSpec:
  """Reads the goal and object shapes of a `LiberoTaskEnv` (or anything with `.problem`/`.scene`).

  Raises:
    ValueError: a goal that is not one `On`/`In` of a movable object (naming the task file).
  """
  problem, scene = env.problem, env.scene
  goal = problem.goal
  if not goal or goal[0].name not in ("On", "In") or len(goal[0].args) != 2:
    raise ValueError(f"{problem.source}: the scripted expert needs a goal (On|In <object> "
                     f"<target>), got {[(p.name, p.args) for p in goal]}")
  if len(goal) > 1:
    raise ValueError(f"{problem.source}: the scripted expert handles one goal predicate, got "
                     f"{len(goal)}")
  relation, (obj, target) = goal[0].name, goal[0].args
  models = scene.object_models
  if obj not in models or not models[obj].movable:
    raise ValueError(f"{problem.source}: goal object {obj!r} is not a movable object")
  target_is_object = target in models
  if relation == "In" and target_is_object:
    raise ValueError(f"{problem.source}: In({obj}, {target}) needs a region site as target")
  target_top = grasps.collision_extent(models[target])[1] if target_is_object else 0.0
  m = scene.mj_model
  d = mujoco.MjData(m)
  mujoco.mj_kinematics(m, d)  # joint 2 sits on joint 1's axis: its position never changes
  shoulder = d.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, panda.LINK_BODIES[2])]
  return TaskSpec(
    obj=obj, relation=relation, target=target, target_is_object=target_is_object,
    grasp=grasps.grasp_set(models[obj]), target_top=target_top,
    obstacles=obstacles.ObstacleTable.from_scene(scene, obj),
    shoulder=tuple(float(x) for x in shoulder))
