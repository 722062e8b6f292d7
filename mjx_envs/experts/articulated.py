"""Skills on fixture joints: pull a drawer open / push it shut by its handle, turn a stove knob.

  skill = drawer_skill(scene, "wooden_cabinet_1_middle_region", opening=True)
  skill = knob_skill(scene, "flat_stove_1", turn_on=True)

Both are `skills.MoveSkill`s whose static geometry (handle or knob bar, joint axis, which entry of
`privileged/<fixture>_qpos` moves it) is read from the compiled model at the fixture's nominal
pose, in the fixture's frame; every step places it with the live `privileged/<fixture>_pos/_quat`
and the joint's qpos, so the mocap fixture's per-episode pose and the drawer's opening are
followed.

Drawer (slide joint; LIBERO opens it to q < -0.14, closed is q > 0): the handle bar is too close
to the front panel (1.5 cm) for a pad to hook behind it from above, and a downward hand next to the
cabinet front hits the cabinet with its palm, so the hand comes in horizontally, tool axis into
the drawer, fingers opening vertically, and pinches the bar from above and below. The grip site
sits `HANDLE_PINCH_ABOVE` above the bar so the vertical palm clears the table and what stands on
it; the lower pad reaches the bar first and the pinch ends off-centre, which a rigid bar on a slide
does not mind. It then pulls along the slide a little ahead of the handle (the drawer's damping,
50 N s/m, sets the pull force: leading by `PULL_LEAD` bounds it below what the pinch holds), lets
go and backs away. Closing pushes the handle's face with closed fingers in the same pose; a handle
lower than `LOW_HANDLE` above the fixture's base (LIBERO-10's bottom drawer, 4 cm above the table,
where that pose's palm would be in the table) is pushed by the pads of a downward hand instead.

Knob (hinge about the fixture's z; on at q >= 0.5): a downward pinch across the bar's narrow axis
at the bar's centre (on the hinge axis), then the wrist turns about the vertical through the grip
site, so the pads turn the bar with it.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_envs.experts import grasps, poses
from mjx_envs.experts.config import CLOSE, OPEN, ExpertConfig
from mjx_envs.experts.skills import Move, MoveSkill, hold_entry, rise_from_entry
from mjx_envs.tasks import predicates

HANDLE_PINCH_ABOVE = 0.015  # grip site above the handle bar's centre [m]
HANDLE_STANDOFF = 0.10  # pre-grasp distance in front of the handle, along the pull [m]
PULL_LEAD = 0.04  # pull target this far ahead of the grasped handle [m]
PULL_PAST = 0.01  # pull until this far past LIBERO's open threshold (the slide stops at -0.16)
# Approach speed cap (action norm). The handles are near the arm's reach (elbow at -0.9 rad): at
# full speed the decelerating arm overshot the stand-off by 3 cm, against the command, and the
# slow `align` move then spent its whole 25 steps coming back (LIBERO-Goal task 3, states 0-2).
# At 0.6 the approach takes ~10 steps longer and `align` ends in a few: the open stage is done
# ~10 steps sooner.
APPROACH_SPEED = 0.6
BACK_OFF = 0.08  # after letting go, back away along the pull and up by half of it [m]
# A handle this low above the fixture's base [m] is closed by a downward hand: the horizontal hand's
# palm capsule reaches 12.6 cm below its grip site (half its 20 cm length plus its radius).
LOW_HANDLE = 0.15
PAD_RADIUS = 0.004  # finger pad capsule radius: pads touch a face this far from the grip site [m]
LOW_STANDOFF = 0.05  # downward close: pre-push distance in front of the bar [m]
LOW_ABOVE = 0.10  # ... approached from this far above the bar [m]
LOW_TILT = 0.6  # ... with the tool axis leaning this far away from the cabinet [rad]
KNOB_ABOVE = 0.08  # pre-grasp height above the knob bar [m]
KNOB_TURN = 0.9  # wrist turn after the pinch [rad]; the knob needs 0.5 (plus slip)
KNOB_PAST = 0.2  # stop turning this far past the threshold [rad]


@dataclasses.dataclass(frozen=True)
class JointPart:
  """A fixture joint and the collision box the hand acts on, in the fixture's frame at q = 0.

  Attributes:
    fixture: fixture (mocap entity) name.
    joint: full joint name; `index` its entry in `privileged/<fixture>_qpos`.
    kind: `predicates.joint_kind`: "drawer", "door" or "knob".
    axis: [3] joint axis (fixture frame); `anchor` [3] a point on it (hinges).
    part: [3] centre of the box acted on (handle / knob bar); `half` [3] its half-sizes.
    part_rot: [3, 3] the box's orientation in the fixture frame.
  """

  fixture: str
  joint: str
  index: int
  kind: str
  axis: np.ndarray
  anchor: np.ndarray
  part: np.ndarray
  half: np.ndarray
  part_rot: np.ndarray


def joint_part(scene, fixture: str, joint: str) -> JointPart:
  """Reads a fixture joint's geometry (the part: drawer -> the geom farthest out along the opening
  direction, i.e. the handle; knob -> its bar).

  Raises:
    ValueError: unknown fixture / joint, or a joint body without box collision geoms.
  """
  entity = scene.entities.get(fixture)
  if entity is None or joint not in entity.joint_names:
    raise ValueError(f"{scene.problem.source}: fixture {fixture!r} has no joint {joint!r} "
                     f"(joints: {entity.joint_names if entity else 'no such fixture'})")
  m = scene.mj_model
  d = mujoco.MjData(m)
  mujoco.mj_kinematics(m, d)  # qpos0: articulations at 0, fixtures at their nominal poses
  jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)
  root = entity.body_id
  rot0, pos0 = d.xmat[root].reshape(3, 3), d.xpos[root]
  to_local = lambda p: rot0.T @ (np.asarray(p) - pos0)
  axis = rot0.T @ d.xaxis[jid]
  kind = predicates.joint_kind(joint)
  body = m.jnt_bodyid[jid]
  geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body and m.geom_type[g] == 6
           and (m.geom_contype[g] | m.geom_conaffinity[g])]
  if not geoms:
    raise ValueError(f"{scene.problem.source}: joint {joint!r} moves no collision box")
  centres = np.array([to_local(d.geom_xpos[g]) for g in geoms])
  if kind == "drawer":  # opening is q decreasing: the handle is farthest along -axis
    g = geoms[int(np.argmax(centres @ -axis))]
  else:
    g = geoms[int(np.argmax([np.prod(m.geom_size[k]) for k in geoms]))]
  return JointPart(
    fixture=fixture, joint=joint, index=entity.joint_names.index(joint), kind=kind,
    axis=axis.astype(np.float32), anchor=to_local(d.xanchor[jid]).astype(np.float32),
    part=to_local(d.geom_xpos[g]).astype(np.float32),
    half=np.asarray(m.geom_size[g], np.float32),
    part_rot=(rot0.T @ d.geom_xmat[g].reshape(3, 3)).astype(np.float32))


def fixture_frame(obs, fixture):
  """(position [3], rotation [3, 3]) of a mocap fixture, world, from its privileged pose."""
  return (obs[f"privileged/{fixture}_pos"],
          grasps.quat_xyzw_to_mat(obs[f"privileged/{fixture}_quat"]))


def joint_q(obs, jp: JointPart):
  """The joint's live qpos (a scalar) from `privileged/<fixture>_qpos`."""
  return obs[f"privileged/{jp.fixture}_qpos"][jp.index]


# ---- drawers -------------------------------------------------------------------------------------


def _handle(obs, jp: JointPart):
  """(handle centre [3], unit opening direction [3], world): follows the fixture and the slide."""
  pos, rot = fixture_frame(obs, jp.fixture)
  axis = rot @ jnp.asarray(jp.axis)
  return pos + rot @ jnp.asarray(jp.part) + axis * joint_q(obs, jp), -axis


def _rz(angle):
  return jnp.stack([0.0 * angle, 0.0 * angle, jnp.sin(angle / 2), jnp.cos(angle / 2)])


def _axis_angle(axis, angle):
  return jnp.concatenate([jnp.sin(angle / 2) * axis, jnp.cos(angle / 2)[None]])


def horizontal_quats(u):
  """[2, 4] xyzw hand orientations with the tool axis along -u (u horizontal) and the fingers
  opening vertically: a downward hand turned so its x axis is perpendicular to u, pitched 90
  degrees about that axis; the two differ by a half turn about the tool axis."""
  phi = jnp.arctan2(u[1], u[0])
  out = []
  for sign in (1.0, -1.0):
    yaw = phi + sign * math.pi / 2
    hand_x = jnp.stack([jnp.cos(yaw), jnp.sin(yaw), 0.0 * yaw])
    out.append(poses.quat_mul(_axis_angle(hand_x, sign * math.pi / 2), poses.down_quat(yaw)))
  return jnp.stack(out)


def drawer_skill(scene, site: str, opening: bool = True,
                 config: ExpertConfig = ExpertConfig()) -> MoveSkill:
  """Opens (or closes) the drawer whose slide moves region `site` (see the module docstring).

  Raises:
    ValueError: `site` is not a drawer region (no slide joint moves it).
  """
  info = scene.sites.get(site)
  if info is None or len(info.joint_names) != 1 or info.parent is None:
    raise ValueError(f"{scene.problem.source}: {site!r} is not a drawer region (a site moved by "
                     "one slide joint of a fixture)")
  jp = joint_part(scene, info.parent, info.joint_names[0])
  if jp.kind != "drawer":
    raise ValueError(f"{scene.problem.source}: {site!r} moves with {jp.joint!r}, not a drawer")
  open_below, closed_above = predicates.OPEN_CLOSE["drawer"]
  front = float(jp.half[np.argmax(np.abs(jp.part_rot.T @ jp.axis))])  # bar half-depth
  up = jnp.array([0.0, 0.0, 1.0])

  def prepare(obs, key):  # of the two horizontal hands, the one nearer to the current hand
    del key
    quats = horizontal_quats(_handle(obs, jp)[1])
    errs = jnp.stack([jnp.linalg.norm(poses.rotation_error(q, obs["eef_quat"])) for q in quats])
    return jnp.argmin(errs).astype(jnp.float32)[None]

  def hand(obs, carry):
    return horizontal_quats(_handle(obs, jp)[1])[carry.memo[0].astype(jnp.int32)]

  def at(offset_u, offset_z):
    def target(obs, carry):
      h, u = _handle(obs, jp)
      return h + offset_u * u + offset_z * up, hand(obs, carry)
    return target

  def pull(obs, carry):  # keep the grasp offset to the live handle, lead it along the slide
    h, u = _handle(obs, jp)
    return carry.entry_pos + (h - carry.entry_aux) + PULL_LEAD * u, carry.entry_quat

  def back_off(obs, carry):
    u = _handle(obs, jp)[1]
    return carry.entry_pos + BACK_OFF * u + 0.5 * BACK_OFF * up, carry.entry_quat

  aux = lambda obs: _handle(obs, jp)[0]
  if opening:
    success = lambda obs: joint_q(obs, jp) < open_below
    moves = (
      Move("approach", at(HANDLE_STANDOFF, HANDLE_PINCH_ABOVE), OPEN, 0.015, 0.1, max_steps=150,
           speed=APPROACH_SPEED),
      # Square up in front of the handle first: height and side are right before going in, so
      # the palm, 10 cm below the grip site, never sags onto what stands below the handle.
      Move("align", at(HANDLE_STANDOFF, HANDLE_PINCH_ABOVE), OPEN, 0.006, 0.06, max_steps=25,
           speed=0.3),
      Move("insert", at(0.0, HANDLE_PINCH_ABOVE), OPEN, 0.005, 0.08, max_steps=60, speed=0.4),
      Move("pinch", hold_entry, CLOSE, min_steps=12, max_steps=12, speed=0.2),
      Move("pull", pull, CLOSE, max_steps=100, speed=0.6,
           until=lambda obs, carry: joint_q(obs, jp) < open_below - PULL_PAST),
      Move("release", hold_entry, OPEN, min_steps=8, max_steps=8, speed=0.2),
      Move("back_off", back_off, OPEN, 0.02, 0.2, max_steps=40),
    )
  elif float(jp.part[2]) < LOW_HANDLE:
    return _close_low_drawer(site, jp, front, config)
  else:
    success = lambda obs: joint_q(obs, jp) > closed_above

    def push(obs, carry):  # fingertips (1.1 cm ahead of the grip site) 2 cm into the handle
      h, u = _handle(obs, jp)
      return h + (front + 0.011 - 0.02) * u, hand(obs, carry)

    moves = (
      Move("approach", at(HANDLE_STANDOFF, 0.0), CLOSE, 0.015, 0.1, max_steps=150),
      Move("push", push, CLOSE, max_steps=120, speed=0.3,
           until=lambda obs, carry: joint_q(obs, jp) > closed_above + 0.002),
      Move("back_off", back_off, CLOSE, 0.02, 0.2, max_steps=40),
    )
  name = "open" if opening else "close"
  return MoveSkill(f"{name}:{site}", moves, success, aux=aux, prepare=prepare, config=config)


def _close_low_drawer(site: str, jp: JointPart, front: float, config: ExpertConfig) -> MoveSkill:
  """Closes a drawer whose handle is too low for the horizontal hand (LIBERO-10's bottom drawer,
  4 cm above the table): the hand points down, fingers closed and along the bar, and pushes the
  bar's face with the pads; the palm capsule, 3.9 cm above the pads, stays above the table.

  Upright, the palm capsule (radius 2.6 cm, 6.5 cm up the tool axis) would reach 2.2 cm further
  towards the cabinet than the pads and meet the handle above (the middle drawer's, 7 cm higher
  and, once the drawer is shut, as far out as the pushed bar), which stopped the push at q =
  -0.009, short of LIBERO's Close (q > 0). Leaning the tool axis `LOW_TILT` away from the cabinet
  moves the capsule 3.7 cm back: 1.5 cm clear of the upper handle."""
  closed_above = predicates.OPEN_CLOSE["drawer"][1]
  up = jnp.array([0.0, 0.0, 1.0])
  horizontal = [i for i in range(3) if abs(float(jp.part_rot[2, i])) < 1e-3]
  along = jp.part_rot[:, max(horizontal, key=lambda i: jp.half[i])]  # the bar's long axis
  along_angle = math.atan2(float(along[1]), float(along[0]))
  face = front + PAD_RADIUS  # grip site from the bar's centre when the pads touch its face

  def hand(obs):  # down, fingers along the bar, the tool axis leaning away from the cabinet
    rot = fixture_frame(obs, jp.fixture)[1]
    yaw = jnp.arctan2(rot[1, 0], rot[0, 0]) + along_angle
    lean = jnp.cross(up, _handle(obs, jp)[1])  # about z x u: the flange tips towards +u
    return poses.quat_mul(_axis_angle(lean, jnp.float32(LOW_TILT)),
                          poses.down_quat(grasps.hand_yaw_for_axis(yaw)))

  def at(offset_u, offset_z):
    def target(obs, carry):
      del carry
      h, u = _handle(obs, jp)
      return h + offset_u * u + offset_z * up, hand(obs)
    return target

  def back_off(obs, carry):
    u = _handle(obs, jp)[1]
    return carry.entry_pos + BACK_OFF * u + BACK_OFF * up, carry.entry_quat

  moves = (
    Move("above", at(face + LOW_STANDOFF, LOW_ABOVE), CLOSE, 0.015, 0.1, max_steps=150),
    Move("descend", at(face + LOW_STANDOFF, 0.0), CLOSE, 0.01, 0.08, max_steps=60, speed=0.5),
    # The target tracks the live handle 2 cm behind its face: the pads keep pressing as it slides.
    Move("push", at(face - 0.02, 0.0), CLOSE, max_steps=120, speed=0.4, precise=False,
         until=lambda obs, carry: joint_q(obs, jp) > closed_above + 0.002),
    Move("back_off", back_off, CLOSE, 0.02, 0.2, max_steps=40),
  )
  return MoveSkill(f"close:{site}", moves, lambda obs: joint_q(obs, jp) > closed_above,
                   config=config)


# ---- knobs ---------------------------------------------------------------------------------------


def knob_skill(scene, fixture: str, turn_on: bool = True,
               config: ExpertConfig = ExpertConfig()) -> MoveSkill:
  """Turns a fixture's knob on (or off) by pinching its bar and turning the wrist.

  Raises:
    ValueError: the fixture has no knob joint, or its bar is off the hinge axis.
  """
  entity = scene.entities.get(fixture)
  joints = [j for j in (entity.joint_names if entity else ()) if predicates.joint_kind(j) == "knob"]
  if len(joints) != 1:
    raise ValueError(f"{scene.problem.source}: {fixture!r} needs exactly one knob joint, has "
                     f"{joints}")
  jp = joint_part(scene, fixture, joints[0])
  if abs(abs(float(jp.axis[2])) - 1.0) > 1e-3:
    raise ValueError(f"{scene.problem.source}: {jp.joint} axis {jp.axis} is not vertical")
  if np.linalg.norm((jp.part - jp.anchor)[:2]) > 1e-3:
    raise ValueError(f"{scene.problem.source}: {fixture}'s knob bar is off its hinge axis")
  # Positive q turns about +axis: the wrist turns by +-KNOB_TURN about world z accordingly.
  turn = KNOB_TURN * float(np.sign(jp.axis[2])) * (1.0 if turn_on else -1.0)
  narrow = int(np.argmin(jp.half[:2]))  # pinch across the bar's narrow horizontal axis
  narrow_dir = jp.part_rot[:, narrow]
  narrow_angle = math.atan2(float(narrow_dir[1]), float(narrow_dir[0]))
  up = jnp.array([0.0, 0.0, 1.0])

  def bar(obs):
    pos, rot = fixture_frame(obs, fixture)
    fixture_yaw = jnp.arctan2(rot[1, 0], rot[0, 0])
    angle = fixture_yaw + narrow_angle + joint_q(obs, jp) * jp.axis[2]
    return pos + rot @ jnp.asarray(jp.part), angle

  def down(obs):  # hand yaw with room to turn: centred half a turn back from the usual centre
    yaw = grasps.wrap_half_turn(bar(obs)[1] + math.pi / 2, grasps.YAW_CENTRE - 0.5 * turn)
    return poses.down_quat(yaw)

  def at(height):
    return lambda obs, carry: (bar(obs)[0] + height * up, down(obs))

  def twist(obs, carry):
    return carry.entry_pos, poses.quat_mul(_rz(jnp.float32(turn)), carry.entry_quat)

  on_from, off_below = predicates.KNOB_ON_FROM, predicates.KNOB_OFF_BELOW
  if turn_on:
    success = lambda obs: joint_q(obs, jp) >= on_from
    until = lambda obs, carry: joint_q(obs, jp) >= on_from + KNOB_PAST
  else:
    success = lambda obs: joint_q(obs, jp) < off_below
    until = lambda obs, carry: joint_q(obs, jp) < off_below - 0.002
  moves = (
    Move("approach", at(KNOB_ABOVE), OPEN, 0.012, 0.08, max_steps=120),
    Move("descend", at(0.0), OPEN, 0.005, 0.06, max_steps=50, speed=0.45),
    Move("pinch", hold_entry, CLOSE, min_steps=12, max_steps=12, speed=0.2),
    Move("turn", twist, CLOSE, 0.01, 0.05, max_steps=60, speed=0.2, until=until),
    Move("release", hold_entry, OPEN, min_steps=8, max_steps=8, speed=0.2),
    Move("rise", rise_from_entry(KNOB_ABOVE), OPEN, 0.02, 0.2, max_steps=40),
  )
  name = "turn_on" if turn_on else "turn_off"
  return MoveSkill(f"{name}:{fixture}", moves, success, config=config)
