"""`push_skill`: slide an object too wide to grasp (a plate) into a table region, in two legs.

  skill = push_skill(scene, "plate_1", "main_table_stove_front_region", target_key="goal0_target")

The path is an L of two axis-aligned legs through a corner, chosen at `init` from the live scene:
of the two corners (x first or y first) the one whose legs pass farthest from the other objects
(`obstacles.segment_distance`, the pushed object's footprint added). For LIBERO-Goal's plate that
is "along y past the cream cheese, then along x": the straight line would sweep the plate over it.

Each leg: hover behind the object (opposite the push direction), go down to pad height, push, lift.
The hand points down with the fingers closed, side by side across the push direction: a 1.6 cm
wide pusher at the middle of the object's trailing side, pads `PAD_ABOVE_TABLE` above the table.
While pushing, the grip site is driven `PUSH_LEAD` ahead of the pose that would just touch the
object from behind, through the object's centre, until the centre reaches the leg's end along the
push. Done when the object's origin is within the region's half-size less `INSIDE_MARGIN`
(horizontally; the predicate's height band holds for anything resting on the table); otherwise
the legs start over from the object's new position.

Status: on LIBERO-Goal's plate this does not yet succeed reliably (the 9 cm x 1 cm plate turns
under the pusher, rides up on the 8 mm pad capsules or drifts into the cream cheese; MJX then
sometimes ejects it). Tried and no better: pads fully open (8.6 cm apart: at the plate's corners,
one corner kicked it sideways), half open (4.8 cm: it turned onto one pad), holding the leg's line
instead of following the plate's drift, plain gain without the integral, and fingertips leaning
forward (`LEAN` 0.3-0.4 rad: the push stalled).
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from mjx_envs.experts import grasps, obstacles, poses
from mjx_envs.experts.config import CLOSE, ExpertConfig
from mjx_envs.experts.skills import Move, MoveSkill

PAD_RADIUS = 0.004  # the pad capsules' radius [m]
BEHIND = 0.012  # hover gap between the pads and the object's trailing side [m]
PUSH_LEAD = 0.015  # push target this far past touching [m]
# Pad bottom above the support while pushing [m]: low, so the pads' straight sides (not their
# rounded ends) meet a 1 cm plate edge; higher, a pad rode up onto the plate and the OSC pressed it
# into the table until the contact blew up.
PAD_ABOVE_TABLE = 0.003
HOVER = 0.05  # hover height above the object's top [m]
INSIDE_MARGIN = 0.008  # done when the origin is this far inside the region (xy) [m]
LEAN = 0.0  # forward lean of the fingertips while pushing [rad] (0.3-0.4 tried: stalls)
GRIP_SWING = 8  # control steps for a full gripper swing (`mjx_envs.control.gripper`)
# Shifts of the L's corner and end along the first leg, tried for obstacle clearance [m]; within
# a LIBERO zone's half-size (4 cm) less `INSIDE_MARGIN`.
CORNER_SHIFTS = (-0.015, 0.0, 0.015)
END_SLACK = 0.006  # a leg ends when the pads are this close to the pose that leaves the centre
                  # at the leg's end [m]


def footprint_half(model) -> float:
  """Largest horizontal half-extent of an object's collision boxes about its origin [m]: how far
  behind its centre the pads touch it (a square plate: its half side)."""
  halves = [max(abs(g.pos[0]) + g.size[0], abs(g.pos[1]) + g.size[1])
            for g in model.geoms if g.collide and g.type == "box"]
  if not halves:
    raise ValueError(f"{model.name}: no collision box to push")
  return float(max(halves))


def push_skill(scene, obj: str, site: str, target_key: str,
               config: ExpertConfig = ExpertConfig()) -> MoveSkill:
  """Pushes `obj` into the table region `site`, whose pose the obs holds as
  `privileged/<target_key>_pos` / `_size`.

  Raises:
    ValueError: `obj` is not an object of the scene.
  """
  models = scene.object_models
  if obj not in models:
    raise ValueError(f"{scene.problem.source}: {obj!r} is not an object of the scene")
  radius = footprint_half(models[obj])
  lo, hi = grasps.collision_extent(models[obj])
  table = obstacles.ObstacleTable.from_scene(scene, obj)
  up = jnp.array([0.0, 0.0, 1.0])

  def region(obs):
    return obs[f"privileged/{target_key}_pos"], obs[f"privileged/{target_key}_size"]

  def prepare(obs, key):
    """memo = [start xy, corner xy, end xy, bottom z]: of the L paths (x or y first, corner and end
    shifted along the first leg by `CORNER_SHIFTS`), the one that passes farthest from the other
    objects and the fixtures."""
    del key
    p = obs[f"privileged/{obj}_pos"]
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
      best = paths[jnp.argmax(clear)]
    else:
      best = paths[1]
    return jnp.concatenate([best, (p[2] + lo)[None]])

  def leg(carry, i):
    """(start [2], end [2], unit direction [2]) of leg i."""
    start = carry.memo[2 * i:2 * i + 2]
    end = carry.memo[2 * i + 2:2 * i + 4]
    d = end - start
    return start, end, d / jnp.maximum(jnp.linalg.norm(d), 1e-6)

  def hand(d):
    """Fingers across the push direction, fingertips leaning `LEAN` forward: the pads' sides then
    press the object's edge forward and down, which keeps its trailing edge from riding up."""
    down = poses.down_quat(grasps.hand_yaw_for_axis(jnp.arctan2(d[1], d[0]) + math.pi / 2))
    axis = jnp.stack([d[1], -d[0], 0.0 * d[0]])  # (-z) x d: turns the tool axis towards +d
    lean = jnp.concatenate([jnp.sin(LEAN / 2) * axis, jnp.cos(LEAN / 2)[None]])
    return poses.quat_mul(lean, down)

  def pad_z(carry):
    return carry.memo[6] + PAD_ABOVE_TABLE + grasps.PAD_HALF_HEIGHT

  def behind(obs, carry, i, z):
    p = obs[f"privileged/{obj}_pos"]
    _, _, d = leg(carry, i)
    xy = p[:2] - d * (radius + PAD_RADIUS + BEHIND)
    return jnp.concatenate([xy, z[None]]), hand(d)

  def hover_z(obs):
    return obs[f"privileged/{obj}_pos"][2] + hi + HOVER

  def above(i):
    return lambda obs, carry: behind(obs, carry, i, hover_z(obs))

  def lower(i):
    return lambda obs, carry: behind(obs, carry, i, pad_z(carry))

  def shove(i):
    def target(obs, carry):
      p = obs[f"privileged/{obj}_pos"]
      start, end, d = leg(carry, i)
      # Touching pose plus a lead, on the leg's line, capped at the pose that leaves the centre
      # at the leg's end: reaching that pose ends the move.
      along = jnp.dot(p[:2] - start, d)
      length = jnp.dot(end - start, d)
      side = jnp.stack([-d[1], d[0]])  # through the object's centre when it drifts sideways
      xy = (start + d * (jnp.minimum(along + PUSH_LEAD, length) - radius - PAD_RADIUS)
            + side * jnp.dot(p[:2] - start, side))
      return jnp.concatenate([xy, pad_z(carry)[None]]), hand(d)
    return target

  def rise(obs, carry):
    return carry.entry_pos + HOVER * up, carry.entry_quat

  def success(obs):
    p = obs[f"privileged/{obj}_pos"]
    centre, half = region(obs)
    return jnp.all(jnp.abs(p[:2] - centre[:2]) < half[:2] - INSIDE_MARGIN)

  def stay(obs, carry):
    return carry.entry_pos, carry.entry_quat

  moves = [Move("close", stay, CLOSE, min_steps=GRIP_SWING, max_steps=GRIP_SWING, speed=0.2)]
  for i in range(2):
    moves += [
      Move(f"above_{i}", above(i), CLOSE, 0.015, 0.15, max_steps=60),
      Move(f"lower_{i}", lower(i), CLOSE, 0.006, 0.15, max_steps=40, speed=0.45),
      Move(f"push_{i}", shove(i), CLOSE, END_SLACK, 0.2, max_steps=120, speed=0.3),
      Move(f"lift_{i}", rise, CLOSE, 0.02, 0.2, max_steps=30),
    ]
  return MoveSkill(f"push:{obj}->{site}", tuple(moves), success, prepare=prepare, config=config)
