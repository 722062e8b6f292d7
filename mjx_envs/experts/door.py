"""Hinged-door skill: swing a fixture's door shut by pushing its outer face (LIBERO-10's microwave).

  skill = door_skill(scene, "microwave_1", closing=True)

A `skills.MoveSkill` like the drawer and knob skills (`articulated`): the door's static geometry
(hinge axis and anchor, the panel box) is read once from the compiled model by
`articulated.joint_part`, in the fixture's frame; every step places it with the live
`privileged/<fixture>_pos/_quat` and the hinge's qpos, so the fixture's per-episode pose and the
door's current angle are followed.

Geometry. In the fixture frame at q = 0 the panel runs from the hinge along `e` (the panel box's
long horizontal axis, pointing away from the hinge) and raising q moves it along `m = axis x e`:
LIBERO's thresholds close a door at q > -0.005 (`predicates.OPEN_CLOSE["door"]`), so closing
pushes the panel's face on the -m side (the outer face, which carries the handle) towards +m.

Hand. Only the finger pads (capsules of radius 4 mm at the grip site) and one capsule across the
palm (radius 2.6 cm, its bottom 3.9 cm above the grip site) collide. The hand points down with its
fingers closed and along the panel, and pushes with the pads `BELOW_TOP` under the door's top
edge: the palm capsule then passes above the door, its handle and the microwave's front panel
(1.4 cm over its top) instead of into them, whatever the door's angle.

Moves: over a point `STANDOFF` outside the face at `PUSH_RADIUS` of the panel's length from the
hinge (high enough to pass over the fixture), down, onto the face, then the swing: the target is
the face point `LEAD` ahead of the live door angle (capped `PAST` beyond closed) and `DEPTH` into
it, so the pads keep pushing the door round the hinge on an arc until it is closed; then the hand
backs away from the closed face and up.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from mjx_envs.experts import articulated, grasps, poses
from mjx_envs.experts.config import CLOSE, ExpertConfig
from mjx_envs.experts.skills import Move, MoveSkill
from mjx_envs.tasks import predicates

BELOW_TOP = 0.025  # grip site below the door's top edge [m] (palm capsule 1.4 cm above it)
PUSH_RADIUS = 0.6  # push point along the panel, as a fraction of its length from the hinge
STANDOFF = 0.06  # pre-push distance outside the face [m]
ABOVE = 0.08  # the approach passes this far above the push height [m]
LEAD = 0.3  # swing target ahead of the live door angle [rad]
PAST = 0.05  # ... at most this far beyond closed [rad]: presses the door onto its stop
DEPTH = 0.01  # swing target this far into the face [m]
BACK_OFF = 0.06  # after closing: away from the face, and up by the same [m]


def _is_door(joint: str) -> bool:
  try:
    return predicates.joint_kind(joint) == "door"
  except predicates.PredicateError:  # a free joint of a movable object
    return False


def _door_frame(jp: articulated.JointPart):
  """Static door geometry in the fixture frame: (e [3], m [3], free-edge radius, outer-face offset
  along m, top height above the anchor), numpy."""
  axis = jp.axis / np.linalg.norm(jp.axis)
  rel = jp.part - jp.anchor
  cols = [jp.part_rot[:, i] for i in range(3)]
  flat = [i for i in range(3) if abs(float(cols[i] @ axis)) < 1e-3]  # horizontal box axes
  along = max(flat, key=lambda i: jp.half[i])
  e = cols[along] * np.sign(float(rel @ cols[along]))
  m = np.cross(axis, e)
  thick = next(i for i in flat if i != along)
  half_m = float(jp.half[thick])
  radius = float(rel @ e) + float(jp.half[along])
  outer = float(rel @ m) - half_m
  top = float(rel @ axis) + float(np.abs(jp.part_rot[2]) @ jp.half)
  return e.astype(np.float32), m.astype(np.float32), radius, outer, top


def door_skill(scene, fixture: str, closing: bool = True,
               config: ExpertConfig = ExpertConfig()) -> MoveSkill:
  """Closes the hinged door of `fixture` by pushing its outer face round the hinge.

  Args:
    scene: the task's `Scene`.
    fixture: a fixture with exactly one door joint (`predicates.joint_kind` "door").
    closing: must be True: no LIBERO task opens a door (LIBERO-10's microwave starts open).
    config: `ExpertConfig` (gains, speed range).

  Raises:
    ValueError: `closing` is False, the fixture has no single door joint, or its hinge is not
      vertical (the push height is measured along it).
  """
  if not closing:
    raise ValueError(f"{scene.problem.source}: opening the door of {fixture!r} has no skill (no "
                     "LIBERO task needs one: LIBERO-10's microwave starts open)")
  entity = scene.entities.get(fixture)
  joints = [j for j in (entity.joint_names if entity else ()) if _is_door(j)]
  if len(joints) != 1:
    raise ValueError(f"{scene.problem.source}: {fixture!r} needs exactly one door joint, has "
                     f"{joints}")
  jp = articulated.joint_part(scene, fixture, joints[0])
  if abs(float(jp.axis[2])) < 1.0 - 1e-3:
    raise ValueError(f"{scene.problem.source}: {jp.joint} axis {jp.axis} is not vertical")
  e0, m0, length, outer, top = _door_frame(jp)
  sign = float(np.sign(jp.axis[2]))  # q about +axis: a world-z rotation by sign * q
  radius = PUSH_RADIUS * length
  height = top - BELOW_TOP
  closed_above = predicates.OPEN_CLOSE["door"][1]
  up = jnp.array([0.0, 0.0, 1.0])

  def frame(obs, angle):
    """World (hinge [3], e [3], m [3]) with the door at `angle`."""
    pos, rot = articulated.fixture_frame(obs, fixture)
    c, s = jnp.cos(sign * angle), jnp.sin(sign * angle)
    rz = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (pos + rot @ jnp.asarray(jp.anchor), rot @ rz @ jnp.asarray(e0),
            rot @ rz @ jnp.asarray(m0))

  def hand(obs):  # fingers along the panel at its live angle
    e = frame(obs, articulated.joint_q(obs, jp))[1]
    return poses.down_quat(grasps.hand_yaw_for_axis(jnp.arctan2(e[1], e[0])))

  def face(offset, lift=0.0, angle_fn=None):
    """Target on the line `offset` along m from the face, at the push radius and height."""
    def target(obs, carry):
      del carry
      q = articulated.joint_q(obs, jp)
      hinge, e, m = frame(obs, q if angle_fn is None else angle_fn(q))
      along_m = outer - articulated.PAD_RADIUS + offset
      pos = hinge + radius * e + along_m * m + (height + lift) * up
      return pos, hand(obs)
    return target

  def back_off(obs, carry):
    m = frame(obs, articulated.joint_q(obs, jp))[2]
    return carry.entry_pos - BACK_OFF * m + BACK_OFF * up, carry.entry_quat

  is_closed = lambda obs: articulated.joint_q(obs, jp) > closed_above
  swing_angle = lambda q: jnp.minimum(q + LEAD, PAST)
  moves = (
    Move("above", face(-STANDOFF, ABOVE), CLOSE, 0.015, 0.1, max_steps=150),
    Move("descend", face(-STANDOFF), CLOSE, 0.01, 0.08, max_steps=60, speed=0.5),
    Move("contact", face(0.005), CLOSE, 0.004, 0.1, max_steps=30, speed=0.3, precise=False),
    Move("swing", face(DEPTH, angle_fn=swing_angle), CLOSE, 0.0, 0.1, max_steps=220, speed=0.5,
         # Until 3 mrad past LIBERO's threshold: the door then rests against its stop.
         precise=False, until=lambda obs, carry: articulated.joint_q(obs, jp) > 0.4 * closed_above),
    Move("back_off", back_off, CLOSE, 0.02, 0.2, max_steps=40),
  )
  return MoveSkill(f"close:{fixture}", moves, is_closed, config=config)
