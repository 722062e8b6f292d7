"""Grasp and placement geometry for the scripted experts, read once from the task's object models.

A grasp is a grip-site pose: a point in the object's frame and the horizontal direction the fingers
close along (the Panda's pads sit +-~4 cm from the grip site along the hand's y axis, the palm
0.039 m above it; `mjx_envs.robot.panda`). Two object shapes occur in LIBERO-Spatial/-Object:

- "rim" (the akita bowl): the hidden "grip"-layer boxes of `objects.base.ring_walls` are the
  wall a gripper pinches. Each gives one candidate: the point on its centre line 1.6 cm below the
  rim, fingers closing radially (one pad inside the bowl, one outside), and the hand tilted about
  the wall's tangent by the wall's flare. The tilt matters: MJX's capsule-box contact clips the
  pad capsule's segment to the wall face and makes one contact per clipped end, so a pad parallel
  to the wall holds it at two points 1.4 cm apart (a couple that keeps the bowl from pivoting out
  of the pinch), while a vertical pad on the 12-degree flared wall touches one end only. The servo
  pinch on a 1 cm wall is weak (kp 1000 x 5 mm = 5 N), so the couple is needed.
- "box" (cans, cartons, flat boxes, bottles): the highest collision box (a bottle's neck, else the
  body) is pinched across one of its two horizontal axes, at a height that keeps the palm above the
  object's top and the pads above the support. An axis wider than the hand opens is not a
  candidate. A round neck that rises above every box (LIBERO-Goal's wine bottle: a capsule up to
  15.8 cm on a 7.2 cm body) is pinched instead, near its top, across `NECK_AXES` directions: a
  palm coming down onto the body landed on the neck and knocked the bottle over (tasks 2 and 9,
  measured). Such a `pendulum` grasp swings about the finger axis.

LIBERO-10's objects fall into these two kinds: the mugs are rims (their hidden "grip" boxes,
`objects.kitchenware`), the moka pot is a box pinched across its upper chamber (5.4 cm), and the
black book, standing upright, a box pinched across its 2.9 cm thickness at its top edge (its 11 cm
width is too wide). A mug's handle renders only, so it would not stop the fingers but would be
drawn through the outer pad: rim candidates within 45 degrees of a render-only part that sticks
out beyond the pinched walls (`_decor_angles`) are dropped, leaving the three walls away from
the handle. The frying pan's highest box is its handle (2.4 cm), which no LIBERO-10 task moves.

`candidate_grasps` turns the static candidates into world poses from the privileged object pose;
`obstacles.score_grasps` ranks them.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from mjx_envs.objects import ObjectModel

# Panda gripper layout in the grip-site frame (mjx_envs.robot.panda: pad capsules 8 mm thick,
# 2.2 cm tall, centred on the grip site; palm capsule 20 cm long whose lowest line is 0.039 m above
# the site). The half-widths below are the older, wider boxes': a conservative clearance margin.
PAD_HALF_HEIGHT = 0.011
PAD_REACH = 0.043  # open pad centre from the grip site along the finger axis [m]
PAD_HALF_WIDTH = 0.009  # pad half-extent across the finger axis, plus 0.5 mm [m]
PALM_ABOVE_SITE = 0.039
PALM_HALF_LENGTH = 0.10  # along the finger axis
PALM_HALF_WIDTH = 0.03  # across it
FLANGE_ABOVE_SITE = 0.204  # flange to grip site along the tool axis (0.107 + 0.097 m)
MAX_GRASP_WIDTH = 0.068  # widest object part we pinch: pads open to ~0.078 m, keep 5 mm each side
# Grip-site height rules [m].
RIM_BELOW_TOP = 0.016  # rim grasp: pads span 0.5-2.7 cm below the rim, palm 2.3 cm above it
PALM_CLEARANCE = 0.009  # box grasp: palm this far above the pinched box's top
PAD_ABOVE_SUPPORT = 0.003  # box grasp: pad bottom this far above the object's bottom


@dataclasses.dataclass(frozen=True)
class GraspSet:
  """Static grasp candidates of one object, in its body frame.

  Attributes:
    kind: "rim" or "box".
    points: [K, 3] grip-site positions in the object frame [m].
    axes: [K] finger-closing direction angles in the object frame (about +z) [rad]; for rims the
      radial outward direction.
    tilts: [K] lean of the pinched part from vertical towards `axes` [rad]: the hand's tool axis
      is tilted by this about the horizontal axis perpendicular to the fingers.
    half_widths: [K] half the pinched width along the fingers [m]: the finger opening (each
      finger's qpos magnitude) at which the pads touch.
    outer_only: True for rim grasps: only the outer pad can meet neighbours (the inner one is
      inside the bowl), False when both pads straddle the object.
    bottom_z: lowest point of the object's collision geometry above its origin [m].
    top_z: highest point of it [m].
    radius: horizontal radius of the object [m] (its `ObjectModel.radius`).
    pendulum: True for a neck pinch: the object hangs from two point contacts and swings freely
      about the finger axis, so the carry should run along the fingers
      (`obstacles.score_grasps(..., toward=...)`).
  """

  kind: str
  points: np.ndarray
  axes: np.ndarray
  tilts: np.ndarray
  half_widths: np.ndarray
  outer_only: bool
  bottom_z: float
  top_z: float
  radius: float
  pendulum: bool = False


def _quat_mat(q) -> np.ndarray:
  w, x, y, z = q
  return np.array([
    [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
    [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
    [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
  ])


def geom_z_extent(g) -> tuple[float, float]:
  """(bottom, top) of a collision geom in its body frame."""
  rot = _quat_mat(g.quat)
  if g.type == "box":
    half_z = float(np.abs(rot[2]) @ np.asarray(g.size))
  elif g.type == "sphere":
    half_z = g.size[0]
  else:  # capsule: half-length along its local z plus the radius
    half_z = abs(rot[2, 2]) * g.size[1] + g.size[0]
  return g.pos[2] - half_z, g.pos[2] + half_z


def collision_extent(model: ObjectModel) -> tuple[float, float]:
  """(bottom, top) of an object's collision geometry above its origin [m]."""
  extents = [geom_z_extent(g) for g in model.geoms if g.collide]
  return min(e[0] for e in extents), max(e[1] for e in extents)


# A rim candidate this close (in angle about the object's axis) to a protruding render-only part is
# dropped: the outer pad, ~1 cm wide, would pass through it.
DECOR_CLEARANCE = math.pi / 4


def _decor_angles(model: ObjectModel, rims) -> list[float]:
  """Directions (object frame, about +z) of visible render-only geoms centred beyond the outer
  face of the rim walls `rims`: parts that stick out, such as a mug's handle."""
  outer = max(math.hypot(g.pos[0], g.pos[1]) + g.size[0] for g in rims)
  return [math.atan2(g.pos[1], g.pos[0]) for g in model.geoms
          if g.visible and not g.collide and math.hypot(g.pos[0], g.pos[1]) > outer]


def _angle_gap(a: float, b: float) -> float:
  return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


# A round neck is pinched across one of this many evenly spaced directions (half a turn covers
# them all: the gripper is symmetric), so `obstacles.score_grasps` can pick the freest one with
# the least wrist rotation.
NECK_AXES = 4


def _neck_grasp(model: ObjectModel, colliding, extents, bottom: float, top: float):
  """The neck pinch of a bottle, or None: when the highest collision geom is an upright capsule
  or cylinder that rises above every box (the wine bottle's neck, 0.074-0.158 m above its 0.072 m
  body), the palm coming down onto the body would land on the neck, knock the bottle over and
  leave the pads above the body. The neck is pinched near its top instead, the palm
  `PALM_CLEARANCE` above it (1 mm, so that the neck's top meets the palm as soon as the bottle
  swings, measured no better: LIBERO-Goal tasks 2 / 9, states 0-3, 1/4 and 0/4 against 1/4 and
  1/4 with 9 mm)."""
  rounds = [(g, e) for g, e in zip(colliding, extents) if g.type in ("capsule", "cylinder")
            and abs(_quat_mat(g.quat)[2, 2]) > 0.999]
  if not rounds:
    return None
  g, (g_bottom, g_top) = max(rounds, key=lambda ge: ge[1][1])
  box_top = max((e[1] for gg, e in zip(colliding, extents) if gg.type == "box"), default=-1.0)
  if g_top <= box_top or 2 * g.size[0] > MAX_GRASP_WIDTH:
    return None
  # Palm just above the neck's top, pads on the straight part (the capsule's end caps are rounded).
  z = g_top - PALM_ABOVE_SITE + PALM_CLEARANCE
  z = min(z, g_top - (g.size[0] if g.type == "capsule" else 0.0) - PAD_HALF_HEIGHT)
  z = max(z, g_bottom + PAD_HALF_HEIGHT)
  k = np.arange(NECK_AXES)
  points = np.tile(np.array([[g.pos[0], g.pos[1], z]], np.float32), (NECK_AXES, 1))
  return GraspSet("box", points, (k * math.pi / NECK_AXES).astype(np.float32),
                  np.zeros(NECK_AXES, np.float32), np.full(NECK_AXES, g.size[0], np.float32),
                  False, bottom, top, model.radius, pendulum=True)


def grasp_set(model: ObjectModel) -> GraspSet:
  """The grasp candidates of a movable object (see the module docstring).

  Raises:
    ValueError: the object is a fixture, or has neither rim capsules nor a box narrow enough to
      pinch (the message names the object and its widths).
  """
  if not model.movable:
    raise ValueError(f"{model.name}: fixtures ({model.type_name}) cannot be grasped")
  colliding = [g for g in model.geoms if g.collide]
  extents = [geom_z_extent(g) for g in colliding]
  bottom, top = collision_extent(model)
  rims = [g for g in colliding if g.layer == "grip" and g.type in ("box", "capsule")]
  if rims:
    points, axes, tilts, widths = [], [], [], []
    decor = _decor_angles(model, rims)
    for g in rims:
      axis = _quat_mat(g.quat)[:, 2]
      if axis[2] < 0:
        axis = -axis
      phi = math.atan2(g.pos[1], g.pos[0])
      if any(_angle_gap(phi, a) < DECOR_CLEARANCE for a in decor):
        continue
      radial = np.array([math.cos(phi), math.sin(phi), 0.0])
      cap_top = geom_z_extent(g)[1]
      z = cap_top - RIM_BELOW_TOP
      # Follow the (possibly flared) wall's centre line down to the grasp height.
      t = (z - g.pos[2]) / axis[2]
      p = np.asarray(g.pos) + t * axis
      r = float(p[:2] @ radial[:2])
      points.append((r * radial[0], r * radial[1], z))
      axes.append(phi)
      tilts.append(math.atan2(float(axis @ radial), float(axis[2])))
      widths.append(g.size[0])  # radial half-thickness (box) or radius (capsule)
    return GraspSet("rim", np.asarray(points, np.float32), np.asarray(axes, np.float32),
                    np.asarray(tilts, np.float32), np.asarray(widths, np.float32), True, bottom,
                    top, model.radius)
  neck = _neck_grasp(model, colliding, extents, bottom, top)
  if neck is not None:
    return neck
  boxes = [(g, e) for g, e in zip(colliding, extents) if g.type == "box"]
  if not boxes:
    raise ValueError(f"{model.name} ({model.type_name}): no rim capsule or box to grasp")
  g, (g_bottom, g_top) = max(boxes, key=lambda ge: ge[1][1])  # the highest box: a bottle's neck
  z = max(g_top - PALM_ABOVE_SITE + PALM_CLEARANCE, g_bottom + PAD_HALF_HEIGHT + PAD_ABOVE_SUPPORT)
  z = min(z, g_top - 0.004)  # keep the pad centre on the object even for very flat boxes
  yaw = 2 * math.atan2(g.quat[3], g.quat[0])  # boxes are upright: only their yaw matters
  points, axes, widths = [], [], []
  for k, half in enumerate(g.size[:2]):
    if 2 * half <= MAX_GRASP_WIDTH:
      points.append((g.pos[0], g.pos[1], z))
      axes.append(yaw + k * math.pi / 2)
      widths.append(half)
  if not points:
    raise ValueError(f"{model.name} ({model.type_name}): box {tuple(2 * s for s in g.size[:2])} m "
                     f"is wider than the gripper's {MAX_GRASP_WIDTH} m on both axes")
  return GraspSet("box", np.asarray(points, np.float32), np.asarray(axes, np.float32),
                  np.zeros(len(points), np.float32), np.asarray(widths, np.float32), False, bottom,
                  top, model.radius)


# ---- JAX side ------------------------------------------------------------------------------------


def quat_xyzw_to_mat(q: jax.Array) -> jax.Array:
  """[4] xyzw quaternion (robosuite's observation order) -> [3, 3] rotation matrix."""
  q = q / jnp.maximum(jnp.linalg.norm(q), 1e-9)
  x, y, z, w = q[0], q[1], q[2], q[3]
  return jnp.array([
    [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
    [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
    [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
  ])


# Centre of the hand-yaw interval. Joint 7 turns the downward hand about world z with the
# opposite sign (yaw ~ pi/4 - q7 near LIBERO's start pose, q7 = pi/4): yaws in [-pi/4, 3pi/4)
# keep q7 within ~[-pi/2, pi/2] of its mid-range 0, far from its +-2.90 limits. Wrapping to
# [-pi/2, pi/2) instead drove q7 into its upper limit for 90-degree grasps at full reach.
YAW_CENTRE = math.pi / 4


def wrap_half_turn(angle: jax.Array, centre: float = 0.0) -> jax.Array:
  """Wraps an angle to [centre - pi/2, centre + pi/2): the two-finger gripper is symmetric under
  a half turn."""
  return jnp.mod(angle - centre + math.pi / 2, math.pi) - math.pi / 2 + centre


def hand_yaw_for_axis(axis_angle: jax.Array) -> jax.Array:
  """Hand yaw in [-pi/4, 3pi/4) that closes the fingers along world direction `axis_angle`.

  With the hand pointing down, `R_hand = Rz(yaw) diag(1, -1, -1)` and the fingers slide along the
  hand's y axis, world direction `yaw - pi/2`; LIBERO's start pose is yaw 0 (fingers along y).
  """
  return wrap_half_turn(axis_angle + math.pi / 2, YAW_CENTRE)


def tool_up(axis_angles: jax.Array, tilts: jax.Array) -> jax.Array:
  """[..., 3] unit vector from the grip site up the tool axis to the flange, for a hand tilted by
  `tilts` towards the finger direction `axis_angles` (`GraspSet.tilts`)."""
  s = jnp.sin(tilts)
  return jnp.stack([s * jnp.cos(axis_angles), s * jnp.sin(axis_angles), jnp.cos(tilts)], -1)


def candidate_grasps(gs: GraspSet, obj_pos: jax.Array, obj_quat: jax.Array):
  """World grip-site points and finger directions of every candidate.

  Args:
    gs: the object's static candidates.
    obj_pos: [3] object origin (world).
    obj_quat: [4] object orientation, xyzw.

  Returns:
    `(points [K, 3], axis_angles [K])`: grip-site targets and finger-closing directions (world).
  """
  rot = quat_xyzw_to_mat(obj_quat)
  points = obj_pos + jnp.asarray(gs.points) @ rot.T
  obj_yaw = jnp.arctan2(rot[1, 0], rot[0, 0])
  return points, jnp.asarray(gs.axes) + obj_yaw
