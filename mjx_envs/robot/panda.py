"""Franka Emika Panda arm and hand, written by us with `mujoco.MjSpec` from published numbers.

# What is modelled, and where each number comes from

The numbers themselves live in `panda_params.py`, each with its source ([FCI], [GAZ], [HAND], [RS]).

* **Kinematics** [FCI]: one body per modified-DH frame. Body `robot0_link{i}` sits at
  `RotX(alpha_{i-1}) TransX(a_{i-1}) TransZ(d_i)` in its parent and carries hinge `robot0_joint{i}`
  about its local z, so MuJoCo's body frames *are* the DH frames and `dh_forward_kinematics` below
  is an independent check of the compiled model. The flange is 0.107 m along joint 7; the hand body
  `robot0_right_hand` is the Franka hand frame (flange rotated -pi/4 about z). With LIBERO's initial
  joints its z axis points down, 3.3 deg off vertical, and its quaternion is (0.9996, 0, -0.028, 0)
  (xyzw); LIBERO observes (0.9996, 0, -0.027, 0).
* **Dynamics** [GAZ]: masses, COMs and full inertia tensors of links 1-7 in the DH frames. Link 0 is
  welded to the world, so it carries no inertia. The hand (0.73 kg [HAND]) and fingers get the
  inertia of a solid box of their visual size (our approximation; Gaz et al. identified the arm
  without the hand). Each arm joint gets an armature of 0.1 kg m^2 (ours; the drives' reflected
  rotor inertia, see `panda_params.ARM_ARMATURE` for why it matters under OSC).
* **Joints and actuators** [FCI, RS]: joint limits from FCI; arm damping (0.1 x 5, 0.01 x 2) as
  robosuite; seven torque motors `robot0_torq_j{i}` limited to +-80 Nm (j1-j5) and
  +-12 Nm (j6-j7). Two finger slides `robot0_finger_joint1` in [0, 0.04] and `robot0_finger_joint2`
  in [-0.04, 0] along the hand's y axis, origin 0.0584 m above the flange, each driven by a position
  servo (kp 1000, force +-20 N) with robosuite's damping 100, armature 1 and friction loss 1.
* **Sites and cameras**: `gripper0_grip_site` 0.097 m along the hand z axis, rotated -90 deg about z
  from the hand frame (robosuite's gripper base frame; the OSC only uses relative rotations, so this
  constant offset does not change control); wrist camera `robot0_eye_in_hand` on the hand at
  (0.05, 0, 0), quat (0, 0.7071, 0.7071, 0), fovy 75 (libero.md section 2), looking along the
  fingers.
* **Geometry (ours)**: visual geoms are primitive capsules, cylinders and boxes sized to the Panda's
  silhouette, white links with dark-grey joint housings, group 1, no collision. Collision is three
  capsules only: the hand (along the finger axis) and the two finger pads (vertical, 8 mm thick,
  2.2 cm tall, friction (2, 0.05, 1e-4) [RS]; see `panda_params.PAD_FRICTION` for its MJX pinch
  problem on light boxes), category GRIPPER (`mjx_envs.collision`), group 3.
  Capsules, not boxes (robosuite's pads are boxes): MJX-JAX's box-box manifold repeats contact
  points when the incident face is clipped to fewer than four corners, and each repeated point is
  one more soft constraint row pushing the same way, so a pad or the palm pressed on a box-shaped
  object gained energy until objects were thrown metres away and the step went NaN (a random-action
  rollout of LIBERO-Object's orange-juice task, ~16% of scripted Spatial grasps). Capsule-box,
  capsule-capsule and capsule-plane are analytic in MJX and give distinct points: a vertical pad
  pressed on a box face touches it at the two clipped ends of its segment (a couple 1.4 cm tall
  against pivoting in the pinch). `arm_collision=True` adds forearm/wrist capsules (category ARM,
  objects only). The pads' inner surfaces sit exactly at the finger joint positions, so the servo
  targets equal the half-opening between the pads. The "mounted" variant adds a visual-only
  pedestal under the base (LIBERO's RethinkMount collides through a cylinder, which MJX cannot pair
  with boxes; objects never reach it).
"""

from __future__ import annotations

import math
from typing import Sequence

import mujoco
import numpy as np

from mjx_envs import collision
from mjx_envs.robot import panda_params as P

# Names fixed by the mjx_envs contract.
ARM_JOINTS = tuple(f"robot0_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("robot0_finger_joint1", "robot0_finger_joint2")
ARM_ACTUATORS = tuple(f"robot0_torq_j{i}" for i in range(1, 8))
FINGER_ACTUATORS = ("robot0_gripper_finger1", "robot0_gripper_finger2")
BASE_BODY = "robot0_base"
LINK_BODIES = tuple(f"robot0_link{i}" for i in range(0, 8))
HAND_BODY = "robot0_right_hand"
FINGER_BODIES = ("gripper0_leftfinger", "gripper0_rightfinger")
GRIP_SITE = "gripper0_grip_site"
WRIST_CAMERA = "robot0_eye_in_hand"
PAD_GEOMS = ("gripper0_finger1_pad", "gripper0_finger2_pad")
HAND_GEOM = "gripper0_hand_collision"
GRIPPER_GEOMS = (HAND_GEOM,) + PAD_GEOMS

INIT_ARM_QPOS = np.array(P.INIT_ARM_QPOS)
INIT_FINGER_QPOS = np.array(P.INIT_FINGER_QPOS)

WHITE = (0.93, 0.93, 0.93, 1.0)
DARK = (0.22, 0.22, 0.24, 1.0)
PEDESTAL = (0.15, 0.15, 0.16, 1.0)

_CAPSULE = mujoco.mjtGeom.mjGEOM_CAPSULE
_CYLINDER = mujoco.mjtGeom.mjGEOM_CYLINDER
_BOX = mujoco.mjtGeom.mjGEOM_BOX

# Visual primitives per link, in the DH link frame: (type, radius, fromto, rgba). Sized by eye to
# the Panda's silhouette; only the renderer sees them.
_LINK_VISUALS: dict[int, tuple[tuple, ...]] = {
  1: ((_CAPSULE, 0.060, (0, 0, -0.19, 0, 0, -0.05), WHITE),),
  2: (
    (_CYLINDER, 0.060, (0, 0, -0.065, 0, 0, 0.065), DARK),
    (_CAPSULE, 0.060, (0, 0, 0, 0, -0.20, 0), WHITE),
  ),
  3: (
    (_CAPSULE, 0.056, (0, 0, -0.12, 0, 0, 0), WHITE),
    (_CAPSULE, 0.055, (0, 0, 0, 0.0825, 0, 0), WHITE),
  ),
  4: (
    (_CYLINDER, 0.058, (0, 0, -0.062, 0, 0, 0.062), DARK),
    (_CAPSULE, 0.055, (0, 0, 0, -0.0825, 0.13, 0), WHITE),
  ),
  5: ((_CAPSULE, 0.050, (0, 0, -0.254, 0, 0, -0.04), WHITE),),
  6: (
    (_CYLINDER, 0.058, (0, 0, -0.055, 0, 0, 0.055), DARK),
    (_CAPSULE, 0.046, (0, 0, 0, 0.088, 0, 0), WHITE),
  ),
  7: (
    (_CYLINDER, 0.046, (0, 0, -0.03, 0, 0, 0.088), WHITE),
    (_CYLINDER, 0.040, (0, 0, 0.088, 0, 0, 0.107), DARK),
  ),
}
# Optional arm collision capsules (category ARM): forearm, wrist, flange.
_ARM_COLLISION: dict[int, tuple[float, tuple]] = {
  5: (0.050, (0, 0, -0.254, 0, 0, -0.04)),
  6: (0.048, (0, 0, 0, 0.088, 0, 0)),
  7: (0.046, (0, 0, -0.03, 0, 0, 0.107)),
}

# Hand and finger boxes (ours), in the hand frame / finger frames: half sizes [m].
_HAND_HALF = (0.030, 0.100, 0.026)  # x (front-back), y (finger axis), z (along the tool)
_HAND_CENTER_Z = 0.032
# Hand collision capsule along the finger axis: its radius is the box's half-height, so the palm's
# lowest line stays 0.039 m above the grip site and the ends reach the box's +-0.10 m.
HAND_RADIUS = _HAND_HALF[2]
HAND_HALF_LENGTH = _HAND_HALF[1] - HAND_RADIUS
_FINGER_HALF = (0.0105, 0.0070, 0.0270)
# Finger pad capsules (vertical, along the hand z): 8 mm thick like robosuite's pad boxes and
# 2.2 cm tall overall; their x extent shrinks from the box's 17 mm to 8 mm (a line contact).
PAD_RADIUS = 0.0040
PAD_HALF_LENGTH = 0.0110 - PAD_RADIUS
_PAD_CENTER_Z = P.GRIP_SITE_Z - P.FINGER_ORIGIN_Z  # pads centred on the grip site height


def _quat_axis_angle(axis: Sequence[float], angle: float) -> np.ndarray:
  axis = np.asarray(axis, float) / np.linalg.norm(axis)
  return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def _box_inertia(mass: float, half: Sequence[float]) -> np.ndarray:
  x, y, z = (2 * h for h in half)
  return mass / 12.0 * np.array([y * y + z * z, x * x + z * z, x * x + y * y])


def _add_visual(body: mujoco.MjsBody, kind, size, rgba, *, fromto=None, pos=None) -> None:
  geom = body.add_geom(type=kind, rgba=rgba, group=collision.GROUP_ROBOT_VISUAL)
  if fromto is not None:
    geom.fromto = fromto
    geom.size = [size, 0, 0]
  else:
    geom.pos = pos
    geom.size = size
  geom.mass = 0.0
  collision.apply(geom, collision.Category.VISUAL)


def _add_hand(spec: mujoco.MjSpec, link7: mujoco.MjsBody) -> None:
  hand = link7.add_body(
    name=HAND_BODY,
    pos=[0, 0, P.FLANGE_D],
    quat=_quat_axis_angle((0, 0, 1), P.HAND_YAW),
  )
  hand.explicitinertial = True
  hand.mass = P.HAND_MASS
  hand.ipos = [0, 0, _HAND_CENTER_Z]
  hand.inertia = _box_inertia(P.HAND_MASS, _HAND_HALF)
  _add_visual(hand, _CYLINDER, [0.040, 0.004, 0], DARK, pos=[0, 0, 0.004])
  _add_visual(hand, _BOX, list(_HAND_HALF), WHITE, pos=[0, 0, _HAND_CENTER_Z])
  geom = hand.add_geom(
    name=HAND_GEOM, type=_CAPSULE, size=[HAND_RADIUS, 0, 0],
    fromto=[0, -HAND_HALF_LENGTH, _HAND_CENTER_Z, 0, HAND_HALF_LENGTH, _HAND_CENTER_Z],
    group=collision.GROUP_COLLISION_ONLY,
  )
  collision.apply(geom, collision.Category.GRIPPER)
  hand.add_site(
    name=GRIP_SITE, pos=[0, 0, P.GRIP_SITE_Z], quat=_quat_axis_angle((0, 0, 1), -math.pi / 2),
    size=[0.005, 0, 0], group=collision.GROUP_COLLISION_ONLY,
  )
  hand.add_camera(
    name=WRIST_CAMERA, pos=[0.05, 0, 0], quat=[0, 0.7071068, 0.7071068, 0], fovy=75.0
  )
  # Finger 1 opens toward +y, finger 2 toward -y; both slide along the hand's y axis, so
  # qpos = (+w/2, -w/2) for an opening w between the pads.
  sides = ((1.0, (0.0, P.FINGER_STROKE)), (-1.0, (-P.FINGER_STROKE, 0.0)))
  for k, (sign, jrange) in enumerate(sides):
    finger = hand.add_body(name=FINGER_BODIES[k], pos=[0, 0, P.FINGER_ORIGIN_Z])
    finger.explicitinertial = True
    finger.mass = P.FINGER_MASS
    finger.ipos = [0, sign * _FINGER_HALF[1], _FINGER_HALF[2]]
    finger.inertia = _box_inertia(P.FINGER_MASS, _FINGER_HALF)
    finger.add_joint(
      name=FINGER_JOINTS[k], type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 1, 0], range=list(jrange),
      damping=P.FINGER_DAMPING, armature=P.FINGER_ARMATURE, frictionloss=P.FINGER_FRICTIONLOSS,
    )
    finger_centre = [0, sign * _FINGER_HALF[1], _FINGER_HALF[2]]
    _add_visual(finger, _BOX, list(_FINGER_HALF), WHITE, pos=finger_centre)
    # Dark rubber pad, drawn 0.2 mm proud of the collision capsule (no coincident surfaces for the
    # ray caster), on the finger's inner face.
    pad_y = sign * PAD_RADIUS
    _add_visual(finger, _CAPSULE, PAD_RADIUS + 2e-4, DARK,
                fromto=[0, pad_y, _PAD_CENTER_Z - PAD_HALF_LENGTH, 0, pad_y,
                        _PAD_CENTER_Z + PAD_HALF_LENGTH])
    pad = finger.add_geom(
      name=PAD_GEOMS[k], type=_CAPSULE, size=[PAD_RADIUS, PAD_HALF_LENGTH, 0],
      pos=[0, pad_y, _PAD_CENTER_Z],
      friction=list(P.PAD_FRICTION), group=collision.GROUP_COLLISION_ONLY,
    )
    collision.apply(pad, collision.Category.GRIPPER)


def add_panda(
  spec: mujoco.MjSpec,
  pos: Sequence[float],
  quat: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
  mounted: bool = False,
  *,
  arm_collision: bool = False,
) -> None:
  """Adds the Panda arm, hand, motors and finger servos to `spec`'s world body.

  Call this before adding objects, so the robot's 7 arm + 2 finger joints come first in qpos and
  its 9 actuators first in ctrl.

  Args:
    spec: the scene being built (e.g. from `mjx_envs.arena.make_arena`).
    pos: world position of the robot base (link 0 origin) [m], e.g. `arena.robot_base_pose(kind)`.
    quat: world orientation of the base, wxyz.
    mounted: add the visual pedestal from the floor (z = 0) up to the base.
    arm_collision: also give the forearm, wrist and flange collision capsules (category ARM, they
      meet objects only). Off by default: each capsule adds one contact pair per object.

  Raises:
    ValueError: if the spec already holds a body named `robot0_base`.
  """
  if any(b.name == BASE_BODY for b in spec.bodies):
    raise ValueError(f"add_panda: the spec already has a body named {BASE_BODY!r}")
  base = spec.worldbody.add_body(name=BASE_BODY, pos=list(pos), quat=list(quat))
  if mounted:
    height = float(pos[2])
    if height <= 0:
      raise ValueError(f"add_panda(mounted=True) needs a base above the floor, got z={height}")
    _add_visual(base, _CYLINDER, [0.16, height / 2, 0], PEDESTAL, pos=[-0.02, 0, -height / 2])
  body = base.add_body(name=LINK_BODIES[0])
  _add_visual(body, _BOX, [0.11, 0.09, 0.025], WHITE, pos=[-0.04, 0, 0.025])
  _add_visual(body, _CYLINDER, [0.07, 0.075, 0], WHITE, pos=[0, 0, 0.075])
  # Joint ranges are radians; MjSpec's compiler reads angles in degrees unless told otherwise.
  angle = (lambda r: list(np.degrees(r))) if spec.compiler.degree else list
  for i, (a, d, alpha) in enumerate(P.DH_PARAMS):
    link = i + 1
    body = body.add_body(
      name=LINK_BODIES[link],
      pos=[a, -math.sin(alpha) * d, math.cos(alpha) * d],
      quat=_quat_axis_angle((1, 0, 0), alpha),
    )
    body.explicitinertial = True
    body.mass = P.LINK_MASS[i]
    body.ipos = list(P.LINK_COM[i])
    body.fullinertia = list(P.LINK_INERTIA[i])
    body.add_joint(
      name=ARM_JOINTS[i], type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1],
      range=angle(P.JOINT_LIMITS[i]), damping=P.ARM_DAMPING[i], armature=P.ARM_ARMATURE,
    )
    for kind, radius, fromto, rgba in _LINK_VISUALS[link]:
      _add_visual(body, kind, radius, rgba, fromto=list(fromto))
    if arm_collision and link in _ARM_COLLISION:
      radius, fromto = _ARM_COLLISION[link]
      geom = body.add_geom(
        name=f"robot0_link{link}_collision", type=_CAPSULE, size=[radius, 0, 0],
        fromto=list(fromto), group=collision.GROUP_COLLISION_ONLY,
      )
      collision.apply(geom, collision.Category.ARM)
  _add_hand(spec, body)

  for i, name in enumerate(ARM_ACTUATORS):
    act = spec.add_actuator(
      name=name, target=ARM_JOINTS[i], trntype=mujoco.mjtTrn.mjTRN_JOINT,
      ctrlrange=[-P.TORQUE_LIMITS[i], P.TORQUE_LIMITS[i]],
    )
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.set_to_motor()
  for k, name in enumerate(FINGER_ACTUATORS):
    lo, hi = (0.0, P.FINGER_STROKE) if k == 0 else (-P.FINGER_STROKE, 0.0)
    act = spec.add_actuator(
      name=name, target=FINGER_JOINTS[k], trntype=mujoco.mjtTrn.mjTRN_JOINT, ctrlrange=[lo, hi],
      forcerange=[-P.FINGER_FORCE_LIMIT, P.FINGER_FORCE_LIMIT],
    )
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.set_to_position(kp=P.FINGER_KP)


def dh_forward_kinematics(q: Sequence[float]) -> dict[str, np.ndarray]:
  """Panda forward kinematics straight from the DH table, independent of MuJoCo.

  Args:
    q: the 7 arm joint angles [rad].

  Returns:
    4x4 homogeneous transforms in the robot base frame: "flange", "hand" (the Franka hand frame,
    i.e. body `robot0_right_hand`) and "grip_site".
  """
  q = np.asarray(q, float)
  if q.shape != (7,):
    raise ValueError(f"dh_forward_kinematics expects 7 joint angles, got shape {q.shape}")

  def rot(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    t = np.eye(4)
    if axis == "x":
      t[1:3, 1:3] = [[c, -s], [s, c]]
    else:
      t[0:2, 0:2] = [[c, -s], [s, c]]
    return t

  def trans(x: float, y: float, z: float) -> np.ndarray:
    t = np.eye(4)
    t[:3, 3] = (x, y, z)
    return t

  t = np.eye(4)
  for (a, d, alpha), theta in zip(P.DH_PARAMS, q):
    t = t @ rot("x", alpha) @ trans(a, 0, 0) @ rot("z", theta) @ trans(0, 0, d)
  flange = t @ trans(0, 0, P.FLANGE_D)
  hand = flange @ rot("z", P.HAND_YAW)
  grip = hand @ trans(0, 0, P.GRIP_SITE_Z) @ rot("z", -math.pi / 2)
  return {"flange": flange, "hand": hand, "grip_site": grip}
