"""What the gripper must keep clear of: the other objects and the fixtures' collision boxes.

Every obstacle is a rounded box standing upright: a horizontal rectangle (centre, yaw, half-sizes)
grown by a radius, between a bottom and a top height. Objects are discs of their `radius` (their
base circle); a fixture contributes one box per collision geom of its body and of its articulated
parts, placed from the live fixture pose (`privileged/<fixture>_pos/_quat`) and, for slide joints
(drawers), the joint position (`privileged/<fixture>_qpos`), so an open drawer's front is where it
is. Hinged parts (the stove knob) are taken as discs that cover every angle.

`ObstacleTable.assemble(obs)` gives a [M, 9] array
`(x, y, cos yaw, sin yaw, half x, half y, radius, bottom z, top z)`, and `distance` the signed
horizontal distance of points to each obstacle. `score_grasps` ranks grasp candidates by the
clearance of the pads and the palm from them, plus a small preference for little wrist rotation,
so e.g. a bowl next to the plate is taken by the wall facing away from it, and a bowl in an open
drawer by a wall whose outer pad misses the drawer front.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from mjx_envs.experts import grasps

COLUMNS = 9


@dataclasses.dataclass(frozen=True)
class FixturePart:
  """One collision box of a fixture, in the fixture frame.

  Attributes:
    fixture: fixture instance name.
    pos: [3] box centre (with the articulation's origin added) at joint position 0.
    half: [2] horizontal half-sizes (before `radius`).
    yaw: box yaw in the fixture frame.
    radius: rounding (hinged parts: their whole horizontal half-diagonal).
    half_z: vertical half-size.
    joint: index into the fixture's `_qpos` observation of the slide joint moving it, or -1.
    axis: [3] that slide joint's axis in the fixture frame.
  """

  fixture: str
  pos: tuple[float, float, float]
  half: tuple[float, float]
  yaw: float
  radius: float
  half_z: float
  joint: int = -1
  axis: tuple[float, float, float] = (0.0, 0.0, 0.0)


def _box_part(fixture: str, geom, origin, joint: int, axis, hinged: bool) -> FixturePart:
  if geom.type == "box":
    half, half_z = (geom.size[0], geom.size[1]), geom.size[2]
  else:  # sphere / capsule: a disc of their radius (upright capsules only in these scenes)
    half, half_z = (0.0, 0.0), grasps.geom_z_extent(geom)[1] - geom.pos[2]
  yaw = 2 * math.atan2(geom.quat[3], geom.quat[0])
  radius = 0.0 if geom.type == "box" else geom.size[0]
  if hinged:
    radius, half, yaw = radius + math.hypot(*half), (0.0, 0.0), 0.0
  pos = tuple(float(o + p) for o, p in zip(origin, geom.pos))
  return FixturePart(fixture, pos, tuple(float(h) for h in half), float(yaw), float(radius),
                     float(half_z), joint, tuple(float(a) for a in axis))


def fixture_parts(model) -> list[FixturePart]:
  """The collision boxes of a fixture `ObjectModel` (root body and articulated parts)."""
  parts = [_box_part(model.name, g, (0.0, 0.0, 0.0), -1, (0, 0, 0), False)
           for g in model.geoms if g.collide]
  for k, art in enumerate(model.articulations):
    slide = art.joint_type == "slide"
    for g in art.geoms:
      if g.collide:
        parts.append(_box_part(model.name, g, art.pos, k if slide else -1, art.axis, not slide))
  return parts


@dataclasses.dataclass(frozen=True)
class ObstacleTable:
  """Static obstacle description of a task; `assemble(obs)` places it.

  Attributes:
    objects: names of the objects that are obstacles (every object but the moved one).
    radius, bottom, top: [M_obj] their base radius and collision extent above their origin.
    parts: the fixtures' collision boxes.
  """

  objects: tuple[str, ...]
  radius: np.ndarray
  bottom: np.ndarray
  top: np.ndarray
  parts: tuple[FixturePart, ...]

  @classmethod
  def from_scene(cls, scene, moved: str) -> "ObstacleTable":
    models = scene.object_models
    objects = tuple(o for o in scene.object_names if o != moved)
    ext = [grasps.collision_extent(models[o]) for o in objects]
    parts = []
    for f in scene.fixture_names:
      parts += fixture_parts(models[f])
    return cls(objects, np.array([models[o].radius for o in objects], np.float32),
               np.array([e[0] for e in ext], np.float32), np.array([e[1] for e in ext], np.float32),
               tuple(parts))

  def __len__(self) -> int:
    return len(self.objects) + len(self.parts)

  @property
  def sliding(self) -> np.ndarray:
    """bool [M]: the rows of `assemble` that move on a slide joint (drawer parts)."""
    return np.array([False] * len(self.objects) + [p.joint >= 0 for p in self.parts], bool)

  @staticmethod
  def _get(obs, key):
    if key not in obs:
      raise KeyError(f"observation {key!r} is missing: the scripted expert needs the privileged "
                     "object and fixture state (LiberoTaskEnv observations)")
    return obs[key]

  def assemble(self, obs: dict[str, jax.Array]) -> jax.Array:
    """[M, 9] obstacles of one world (see the module docstring)."""
    rows = []
    for name, r, lo, hi in zip(self.objects, self.radius, self.bottom, self.top):
      p = self._get(obs, f"privileged/{name}_pos")
      rows.append(jnp.stack([p[0], p[1], 1.0 + 0 * p[0], 0 * p[0], 0 * p[0], 0 * p[0],
                             jnp.float32(r) + 0 * p[0], p[2] + lo, p[2] + hi]))
    for part in self.parts:
      fp = self._get(obs, f"privileged/{part.fixture}_pos")
      rot = grasps.quat_xyzw_to_mat(self._get(obs, f"privileged/{part.fixture}_quat"))
      local = jnp.asarray(part.pos)
      if part.joint >= 0:
        q = self._get(obs, f"privileged/{part.fixture}_qpos")[part.joint]
        local = local + q * jnp.asarray(part.axis)
      c = fp + rot @ local
      yaw = jnp.arctan2(rot[1, 0], rot[0, 0]) + part.yaw
      rows.append(jnp.stack([c[0], c[1], jnp.cos(yaw), jnp.sin(yaw), jnp.float32(part.half[0]),
                             jnp.float32(part.half[1]), jnp.float32(part.radius),
                             c[2] - part.half_z, c[2] + part.half_z]))
    if not rows:
      return jnp.zeros((0, COLUMNS), jnp.float32)
    return jnp.stack(rows).astype(jnp.float32)


def distance(points: jax.Array, obstacles: jax.Array) -> jax.Array:
  """Signed horizontal distance from points [..., 2] to obstacles [M, 9] -> [..., M]."""
  d = points[..., None, :] - obstacles[:, :2]  # [..., M, 2]
  cos, sin = obstacles[:, 2], obstacles[:, 3]
  local = jnp.stack([cos * d[..., 0] + sin * d[..., 1], -sin * d[..., 0] + cos * d[..., 1]], -1)
  outside = jnp.maximum(jnp.abs(local) - obstacles[:, 4:6], 0.0)
  return jnp.linalg.norm(outside, axis=-1) - obstacles[:, 6]


def segment_distance(a: jax.Array, b: jax.Array, obstacles: jax.Array, samples: int = 9):
  """Approximate distance from the segment a-b ([2] each) to each obstacle -> [M].

  Sampled every (|ab| / (samples - 1)); callers inflate by at least half that spacing.
  """
  t = jnp.linspace(0.0, 1.0, samples)[:, None]
  return jnp.min(distance(a + t * (b - a), obstacles), axis=0)


def tallest_near_path(a: jax.Array, b: jax.Array, obstacles: jax.Array,
                      margin: float) -> jax.Array:
  """Top [] of the tallest obstacle within `margin` (xy) of the segment a-b ([2] each), or -inf
  when none is (or there are no obstacles): the height a move along a-b must clear."""
  if not obstacles.shape[0]:
    return jnp.asarray(-jnp.inf)
  near = segment_distance(a, b, obstacles) < margin
  return jnp.max(jnp.where(near, obstacles[:, 8], -jnp.inf))


def score_grasps(gs: grasps.GraspSet, points: jax.Array, axis_angles: jax.Array,
                 obj_pos: jax.Array, obstacles: jax.Array, yaw_now: jax.Array,
                 shoulder: jax.Array, yaw_weight: float = 0.01, clearance_cap: float = 0.03,
                 reach_comfort: float = 0.70, reach_weight: float = 1.0,
                 toward: jax.Array | None = None, swing_weight: float = 0.03,
                 sliding: np.ndarray | None = None, slide_pad_weight: float = 0.5) -> jax.Array:
  """Scores grasp candidates: clearance of pads and palm from obstacles (a pad near a drawer
  costs extra), minus wrist rotation and minus over-reach.

  A pad (palm) only meets obstacles whose top is above the pad's (palm's) bottom at the grasp:
  the hand comes down vertically, so anything higher in its column is in the way. Reach is the
  distance from the shoulder (joint 2) to the flange, which sits `grasps.FLANGE_ABOVE_SITE` up
  the (tilted) tool axis: the Panda's shoulder-to-flange distance tops out near 0.8 m, and a
  rim grasp's tilt moves the flange 4 cm towards or away from the robot, so on far objects
  (a bowl in the open drawer) only the wall facing the robot is reachable.

  Args:
    gs: the object's static candidates.
    points: [K, 3] world grip-site targets (`grasps.candidate_grasps`).
    axis_angles: [K] world finger-closing directions.
    obj_pos: [3] the grasped object's origin.
    obstacles: [M, 9] from `ObstacleTable.assemble`.
    yaw_now: [] current hand yaw.
    shoulder: [3] world position of the Panda's joint 2.
    yaw_weight: score lost per radian of wrist rotation from `yaw_now` [m / rad].
    clearance_cap: clearance above which a candidate counts as free [m].
    reach_comfort: shoulder-to-flange distance up to which reach costs nothing [m].
    reach_weight: score lost per metre of reach beyond `reach_comfort`.
    toward: optional [2] xy the object is carried to. For a `pendulum` grasp (a bottle pinched at
      its neck swings freely about the finger axis) candidates lose `swing_weight` times the
      sine of the angle between their fingers and the carry direction: accelerations along the
      fingers press the bottle into a pad instead of swinging it. Ignored for other grasps.
    swing_weight: see `toward` [m].
    sliding: optional bool [M] (`ObstacleTable.sliding`): the obstacles on a slide joint. A pad
      within `clearance_cap` of one of them also costs `slide_pad_weight` times its missing
      clearance, on top of the overall clearance. An open drawer overhangs what stands in front of
      the cabinet: a palm that overlaps it pushes it back along its slide, but a pad that comes
      down on it lands there. On LIBERO-Goal task 3 (the bowl under the open top drawer) both rim
      grasps along the slide overlap the drawer with the palm by ~2.8 cm and tied. With the grasp
      forced, the wall whose pad met the drawer floor's edge lifted the bowl in 0 of 12 states,
      and the opposite wall in 10 of 12.
    slide_pad_weight: see `sliding`.

  Returns:
    [K] scores (higher is better); clearances are capped, so among free candidates the smallest
    wrist rotation wins.
  """
  u = jnp.stack([jnp.cos(axis_angles), jnp.sin(axis_angles)], -1)  # [K, 2]
  g = points[:, :2]
  if gs.outer_only:
    # The outer pad is the one on the far side of the wall from the object's axis.
    outward = jnp.sign(jnp.sum((g - obj_pos[:2]) * u, -1, keepdims=True))
    pads = (g + grasps.PAD_REACH * outward * u)[:, None]  # [K, 1, 2]
  else:
    pads = jnp.stack([g + grasps.PAD_REACH * u, g - grasps.PAD_REACH * u], 1)  # [K, 2, 2]
  slide_pad = jnp.full(points.shape[:1], clearance_cap)  # no sliding part near: no extra cost
  if obstacles.shape[0] == 0:
    clear = slide_pad
  else:
    top = obstacles[:, 8]
    pad_bottom = points[:, 2] - grasps.PAD_HALF_HEIGHT  # [K]
    palm_bottom = points[:, 2] + grasps.PALM_ABOVE_SITE
    d_pad = jnp.min(distance(pads, obstacles), axis=1) - grasps.PAD_HALF_WIDTH  # [K, M]
    d_pad = jnp.where(top[None] > pad_bottom[:, None], d_pad, jnp.inf)
    ends_a = g - grasps.PALM_HALF_LENGTH * u
    ends_b = g + grasps.PALM_HALF_LENGTH * u
    d_palm = jax.vmap(lambda a, b: segment_distance(a, b, obstacles))(ends_a, ends_b)  # [K, M]
    d_palm = d_palm - grasps.PALM_HALF_WIDTH
    d_palm = jnp.where(top[None] > palm_bottom[:, None], d_palm, jnp.inf)
    clear = jnp.minimum(jnp.min(d_pad, -1), jnp.min(d_palm, -1))
    if sliding is not None and np.any(sliding):
      slide_pad = jnp.min(d_pad[:, np.asarray(sliding, bool)], -1)
  # The hand turns to the wrapped yaw in [-pi/4, 3pi/4) (keeps joint 7 far from its limits);
  # the commanded rotation is the plain difference to the current yaw.
  turn = jnp.abs(grasps.hand_yaw_for_axis(axis_angles) - yaw_now)
  flange = points + grasps.FLANGE_ABOVE_SITE * grasps.tool_up(axis_angles, jnp.asarray(gs.tilts))
  reach = jnp.linalg.norm(flange - shoulder, axis=-1)
  over = jnp.maximum(reach - reach_comfort, 0.0)
  score = (jnp.minimum(clear, clearance_cap) - yaw_weight * turn - reach_weight * over
           + slide_pad_weight * (jnp.minimum(slide_pad, clearance_cap) - clearance_cap))
  if toward is not None and gs.pendulum:
    d = jnp.asarray(toward)[:2] - obj_pos[:2]
    d = d / jnp.maximum(jnp.linalg.norm(d), 1e-6)
    score = score - swing_weight * jnp.abs(u[:, 0] * d[1] - u[:, 1] * d[0])
  return score
