"""`push_skill`: slide an object too wide to grasp (a plate) into a table region, in two legs.

  skill = push_skill(scene, "plate_1", "main_table_stove_front_region", target_key="goal0_target")

The path is an L of two axis-aligned legs through a corner, chosen at `init` from the live scene:
of the two corners (x first or y first), each shifted along the first leg by `CORNER_SHIFTS`, the
shortest whose legs keep the object's footprint clear of the other objects
(`obstacles.segment_distance`). For LIBERO-Goal's plate that is "along y past the cream cheese,
then along x": the straight line would sweep the plate over it.

The object is dragged, not pushed: for each leg the closed fingers come down on its top at its
centre and press it (pad target `PRESS` below its top face; the OSC's gravity sag adds to that),
and the hand then moves it by friction, led at most `DRAG_LEAD` ahead so the press keeps its share
of the action. The pads' friction (2) exceeds the object's on the table (1), so a press of a few
newtons holds a 30 g plate. The hand's target is the waypoint plus the live hand-to-object offset
(the pick-and-place carry's law), so a plate that lags under the pads is still brought to the
waypoint. The first leg ends when the object's origin has come within `CORNER_TOL` of the corner
along it, the second when it is `INSIDE_MARGIN` inside the region (horizontally; the predicate's
height band holds for anything resting on the table); either ends early when the pads come within
`SLIP_MARGIN` of the object's edge, and a second leg that starts short of the corner (the pads
slipped) first finishes the first leg. After each leg the hand
lifts and re-centres on the object. If the region does not hold the object after the second leg,
the moves start over from where it is.

Tuning (LIBERO-Goal task 5, states 0-3, CPU): a shallow press (3 mm) let the pads slide over the
plate or tip it; 8-9 mm held it on every first leg at ~2 mm per step; starting the second leg from
the first leg's off-centre contact left too little margin (the re-centring).

Why not a push against the trailing edge (the earlier skill): a 1 cm plate edge under 8 mm pad
capsules turned under the pusher, rode up onto the pads (and was flipped by the lift) or was
ejected by MJX, and the pads rubbing on the edge moved it ~1 mm per step, too slow for the 300-step
episode (measured on LIBERO-Goal task 5, states 0-3: 0/4).
"""

from __future__ import annotations

import jax.numpy as jnp

from mjx_envs.experts import grasps, obstacles, poses
from mjx_envs.experts.config import CLOSE, ExpertConfig
from mjx_envs.experts.skills import Move, MoveSkill, hold_entry, rise_from_entry

HOVER = 0.05  # hover height of the pads above the object's top [m]
# Pad bottom target this far below the object's top while pressing and dragging [m]: the OSC's
# force grows with it (~kp * PRESS * task inertia, a few N); the contact stops the pads well above
# the table (the plate is 1 cm thick).
PRESS = 0.009
# The dragged object is led at most this far ahead of where it is [m]: a far waypoint would
# saturate the action norm with the horizontal error and starve the press.
DRAG_LEAD = 0.03
TOUCH_TOL = 0.004  # the lowering ends this close to touching height (or when stopped) [m]
CORNER_TOL = 0.012  # the first leg ends when the object is this close to the corner [m]
INSIDE_MARGIN = 0.008  # done when the origin is this far inside the region (xy) [m]
SLIP_MARGIN = 0.01  # pads this close to the object's edge (xy): they are sliding off [m]
GRIP_SWING = 8  # control steps for a full gripper swing (`mjx_envs.control.gripper`)
DRAG_SPEED = 0.55  # action-norm cap while dragging (times the episode speed factor)
# Shifts of the L's corner and end along the first leg, tried for obstacle clearance [m]; within
# a LIBERO zone's half-size (4 cm) less `INSIDE_MARGIN`.
CORNER_SHIFTS = (-0.015, 0.0, 0.015)
PATH_CLEARANCE = 0.01  # the object's footprint this far from the obstacles along the path [m]


def footprint_half(model) -> float:
  """Largest horizontal half-extent of an object's collision boxes about its origin [m] (a square
  plate: its half side): the object's reach beyond its dragged centre."""
  halves = [max(abs(g.pos[0]) + g.size[0], abs(g.pos[1]) + g.size[1])
            for g in model.geoms if g.collide and g.type == "box"]
  if not halves:
    raise ValueError(f"{model.name}: no collision box to push")
  return float(max(halves))


def push_skill(scene, obj: str, site: str, target_key: str,
               config: ExpertConfig = ExpertConfig()) -> MoveSkill:
  """Drags `obj` into the table region `site`, whose pose the obs holds as
  `privileged/<target_key>_pos` / `_size` (see the module docstring).

  The skill's `memo` is `[start xy, corner xy, end xy, object bottom z, hand yaw]` (object origin
  path, chosen at `init`).

  Raises:
    ValueError: `obj` is not an object of the scene, or has no collision box.
  """
  models = scene.object_models
  if obj not in models:
    raise ValueError(f"{scene.problem.source}: {obj!r} is not an object of the scene")
  half = footprint_half(models[obj])
  lo, hi = grasps.collision_extent(models[obj])
  table = obstacles.ObstacleTable.from_scene(scene, obj)

  def region(obs):
    return obs[f"privileged/{target_key}_pos"], obs[f"privileged/{target_key}_size"]

  def pos(obs):
    return obs[f"privileged/{obj}_pos"]

  def prepare(obs, key):
    """Of the L paths (x or y first, corner and end shifted along the first leg by
    `CORNER_SHIFTS`), the shortest that keeps clear of the other objects and the fixtures; and the
    hand's current yaw, kept while dragging (no wrist turn needed)."""
    del key
    p = pos(obs)
    centre = region(obs)[0][:2]
    paths = []
    for first in (0, 1):  # the axis of the first leg
      for shift in CORNER_SHIFTS:
        end = centre.at[1 - first].add(shift)
        corner = p[:2].at[1 - first].set(end[1 - first])
        paths.append(jnp.concatenate([p[:2], corner, end]))
    paths = jnp.stack(paths)
    obst = table.assemble(obs)
    if obst.shape[0]:
      clear = jnp.stack([jnp.minimum(
        jnp.min(obstacles.segment_distance(q[0:2], q[2:4], obst)),
        jnp.min(obstacles.segment_distance(q[2:4], q[4:6], obst))) for q in paths])
      # The shortest of the paths that keep the object's footprint `PATH_CLEARANCE` clear (time
      # is short: ~2 mm per step), else the clearest.
      length = (jnp.linalg.norm(paths[:, 2:4] - paths[:, 0:2], axis=-1)
                + jnp.linalg.norm(paths[:, 4:6] - paths[:, 2:4], axis=-1))
      ok = clear > half + PATH_CLEARANCE
      best = paths[jnp.where(jnp.any(ok), jnp.argmin(jnp.where(ok, length, jnp.inf)),
                             jnp.argmax(clear))]
    else:
      best = paths[1]
    yaw = grasps.wrap_half_turn(poses.hand_yaw(obs["eef_quat"]), grasps.YAW_CENTRE)
    return jnp.concatenate([best, (p[2] + lo)[None], yaw[None]])

  def hand(carry):
    return poses.down_quat(carry.memo[7])

  def top_z(obs):
    return pos(obs)[2] + hi

  def above(obs, carry):
    z = top_z(obs) + HOVER + grasps.PAD_HALF_HEIGHT
    return jnp.concatenate([pos(obs)[:2], z[None]]), hand(carry)

  def touch(obs, carry):
    return jnp.concatenate([pos(obs)[:2], (top_z(obs) + grasps.PAD_HALF_HEIGHT)[None]]), hand(carry)

  def past_corner(obs, carry):
    """The object has come (within `CORNER_TOL`) to the corner along the first leg."""
    p, start, corner = pos(obs)[:2], carry.memo[0:2], carry.memo[2:4]
    length = jnp.linalg.norm(corner - start)
    along = jnp.dot(p - start, (corner - start) / jnp.maximum(length, 1e-6))
    return along > length - CORNER_TOL

  def drag(i):
    def target(obs, carry):
      p = pos(obs)[:2]
      # The second leg finishes the first when the pads slipped before the corner (going
      # straight for the end from there would sweep the plate over the cream cheese).
      waypoint = carry.memo[2:4] if i == 0 else jnp.where(past_corner(obs, carry),
                                                          carry.memo[4:6], carry.memo[2:4])
      lead = poses.cap_norm(waypoint - p, DRAG_LEAD)
      offset = obs["eef_pos"][:2] - p  # live: follows a plate slipping under the pads
      z = top_z(obs) + grasps.PAD_HALF_HEIGHT - PRESS
      return jnp.concatenate([p + lead + offset, z[None]]), hand(carry)
    return target

  def slipped(obs):  # the pads have slid off the object's top: lift and start over
    return jnp.linalg.norm(obs["eef_pos"][:2] - pos(obs)[:2]) > half - SLIP_MARGIN

  def at_corner(obs, carry):
    return past_corner(obs, carry) | slipped(obs)

  def success(obs):
    centre, size = region(obs)
    return jnp.all(jnp.abs(pos(obs)[:2] - centre[:2]) < size[:2] - INSIDE_MARGIN)

  # Each leg starts with the pads re-centred on the object (a plate lags the hand by ~1.5 cm
  # while dragged; starting the second leg from there left too little margin to its edge). The
  # press targets lie below the contact, so "reached" (tolerance 1 mm) never ends a drag: its
  # `until` does, or its time limit.
  moves = [Move("close", hold_entry, CLOSE, min_steps=GRIP_SWING, max_steps=GRIP_SWING, speed=0.2)]
  for i, until in ((0, at_corner), (1, lambda obs, carry: success(obs) | slipped(obs))):
    moves += [
      Move(f"above_{i}", above, CLOSE, 0.012, 0.12, max_steps=80),
      Move(f"lower_{i}", touch, CLOSE, TOUCH_TOL, 0.15, max_steps=40, speed=0.3),
      Move(f"drag_{i}", drag(i), CLOSE, 0.001, 3.2, max_steps=120, speed=DRAG_SPEED,
           precise=False, until=until),
      Move(f"lift_{i}", rise_from_entry(HOVER), CLOSE, 0.02, 0.2, max_steps=30),
    ]
  return MoveSkill(f"push:{obj}->{site}", tuple(moves), success, prepare=prepare, config=config)
