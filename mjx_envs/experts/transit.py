"""`clear_skill`: between two stages, take the hand over what stands between it and the next object.

  skill = clear_skill(scene, "akita_black_bowl_1")   # before the pick-and-place of a later stage

A stage that ends at a fixture (the drawer skill backs away 8 cm in front of the handle it pulled
open) leaves the hand where the next stage's straight approach can run into the fixture: on
LIBERO-Goal task 3 ("open the top drawer and put the bowl inside") the pick-and-place approach went
from the open drawer's handle to above the bowl through the drawer's front panel and pushed the
drawer shut (states 0 and 3 of the first four). This skill runs before such a stage: when an
obstacle stands in the straight way from the hand to the next stage's approach point above the
object (within `HAND_RADIUS` of it, overlapping the hand's height), the hand rises straight up to
`CLEARANCE` above the tallest obstacle near the horizontal path (`PATH_MARGIN`), then goes over the
object at that height; the next stage then comes down onto the
object from above. With nothing in the way the skill is done at `init` and costs one step.

Heights come from `obstacles.ObstacleTable` (live fixture poses and drawer slides), so the open
drawer's front is where it is.

Known limit (task 3, not solved here): in some initial states the bowl stands partly under the
opened drawer (its bottom, 1.05 m, overhangs the bowl by ~3 cm; states 1 and 2 of the first four).
The hand then comes over the bowl, but the chosen rim grasp puts the hand against the drawer's
side, and a straight lift would meet the drawer's bottom. Opening the drawer only as far as the
place needs (the goal is `In`, not `Open`) or lifting the bowl out sideways first would fix it;
both belong to the drawer skill and the pick-and-place expert.
"""

from __future__ import annotations

import jax.numpy as jnp

from mjx_envs.experts import grasps, obstacles
from mjx_envs.experts.config import OPEN, ExpertConfig
from mjx_envs.experts.skills import Move, MoveSkill

PATH_MARGIN = 0.08  # obstacles this close (xy) to the hand's path set the crossing height [m]
CLEARANCE = 0.03  # pad bottom this far above the tallest of them while crossing [m]
# The next stage's approach ends about this far above the object's top [m]
# (`ExpertConfig.pregrasp_height` above a grasp point a few cm below the top).
APPROACH_ABOVE = 0.05
# The way counts as blocked where an obstacle comes within HAND_RADIUS (xy) of a point of the
# straight line from the hand to that approach point and overlaps the hand's height there: from
# the pads' bottom (less `CLEARANCE / 2`) to `HAND_TOP` above the grip site (palm and knuckles).
HAND_RADIUS = 0.05
HAND_TOP = 0.10
SAMPLES = 9
OVER_TOL = 0.02  # over the object within this (xy) [m]


def clear_skill(scene, obj: str, config: ExpertConfig = ExpertConfig()) -> MoveSkill:
  """Takes the hand up and over to above `obj` when something stands in the way (see the module
  docstring).

  Raises:
    ValueError: `obj` is not an object of the scene.
  """
  models = scene.object_models
  if obj not in models:
    raise ValueError(f"{scene.problem.source}: {obj!r} is not an object of the scene")
  top = grasps.collision_extent(models[obj])[1]
  table = obstacles.ObstacleTable.from_scene(scene, obj)

  def tallest(obs, start_xy):
    """Top of the tallest obstacle near the path from `start_xy` to the object [], or -inf."""
    return obstacles.tallest_near_path(start_xy, obs[f"privileged/{obj}_pos"][:2],
                                       table.assemble(obs), PATH_MARGIN)

  def safe_z(obs):
    """Grip-site height that crosses the obstacles on the way from the hand to the object."""
    return tallest(obs, obs["eef_pos"][:2]) + grasps.PAD_HALF_HEIGHT + CLEARANCE

  def blocked(obs):
    obst = table.assemble(obs)
    if not obst.shape[0]:
      return jnp.zeros((), bool)
    eef, p = obs["eef_pos"], obs[f"privileged/{obj}_pos"]
    end = jnp.concatenate([p[:2], (p[2] + top + APPROACH_ABOVE)[None]])
    pts = eef + jnp.linspace(0.0, 1.0, SAMPLES)[:, None] * (end - eef)  # [K, 3]
    near = obstacles.distance(pts[:, :2], obst) < HAND_RADIUS  # [K, M]
    low = pts[:, 2:3] - grasps.PAD_HALF_HEIGHT - 0.5 * CLEARANCE
    overlap = (obst[None, :, 8] > low) & (obst[None, :, 7] < pts[:, 2:3] + HAND_TOP)
    return jnp.any(near & overlap)

  def over(obs):
    eef, p = obs["eef_pos"], obs[f"privileged/{obj}_pos"]
    return jnp.linalg.norm(eef[:2] - p[:2]) < OVER_TOL

  def success(obs):
    # Over the object (the path left is straight down), or nothing in the way.
    return over(obs) | ~blocked(obs)

  def prepare(obs, key):  # memo = [crossing height], fixed when the skill starts
    del key
    return jnp.maximum(safe_z(obs), obs["eef_pos"][2])[None]

  def rise(obs, carry):
    return jnp.concatenate([carry.entry_pos[:2], carry.memo[:1]]), carry.entry_quat

  def cross(obs, carry):
    p = obs[f"privileged/{obj}_pos"]
    return jnp.concatenate([p[:2], carry.memo[:1]]), carry.entry_quat

  moves = (
    Move("rise", rise, OPEN, 0.015, 0.3, max_steps=40),
    Move("over", cross, OPEN, OVER_TOL * 0.75, 0.3, max_steps=80),
  )
  return MoveSkill(f"clear:{obj}", moves, success, prepare=prepare, config=config)
