"""Pick an object, turn it in the hand, lower it into a slot (the book into the caddy's back slot).

  skill = slot_place_skill(scene, "black_book_1", "desk_caddy_1_back_contain_region")
  if needs_turn(scene, "black_book_1", region): ...       # planner.make_expert's test

`scripted.ScriptedExpert` keeps the hand's yaw from grasp to release, so an object only fits a
slot it already stands parallel to. LIBERO-10 task 5 samples the upright book at yaw -135..-90
degrees and the caddy at yaw pi, whose back slot (4.1 cm between its walls, the book 2.9 cm thick)
runs along world y: the book must turn by 45-90 degrees (measured with the scripted expert: 0/4,
the book ending on the walls or in the middle compartment; 4/4 with the caddy turned to face the
book, `tests/mjx_envs/test_libero_10_grasps.py`).

This skill is a `skills.MoveSkill`: the object's single box grasp (`grasps.grasp_set`: pinched
across the book's thickness at its top edge, palm above it, pads above the slot's walls when it
stands on the floor), lifted, carried over the slot while the wrist turns the fingers onto the
slot's narrow axis (in the grasps' yaw range, up to ~130 degrees of turn), squared up over the slot
with the object's measured offset from the grip site (it hangs a little off-centre), lowered until
the object stands on the slot's floor, let go, and the hand rises. The slot's narrow axis and floor
come from the live region observation (`privileged/<target_key>_pos/_size`) and its fixture's
pose, so the caddy's per-episode pose is followed.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from mjx_envs.experts import grasps, poses
from mjx_envs.experts.config import CLOSE, OPEN, ExpertConfig
from mjx_envs.experts.skills import Move, MoveSkill, hold_entry, rise_from_entry

PREGRASP = 0.09  # approach this far above the grasp point [m]
LIFT = 0.14  # lift the grasp point this far [m]
CARRY_ABOVE = 0.12  # carry with the object's bottom this far above the slot's floor [m]
HOVER = 0.004  # let go with the object's bottom this far above the floor [m]
PINCH_STEPS = 15
RELEASE_STEPS = 10
RISE = 0.10  # after letting go [m]


def needs_turn(scene, obj: str, region: str) -> bool:
  """True when `obj`'s longer horizontal half-extent exceeds `region`'s narrower horizontal
  half-size, so it must stand along the region's long axis (the book and the caddy's slots), and
  the object has the single box grasp this skill handles."""
  site = scene.sites.get(region)
  model = scene.object_models.get(obj)
  if site is None or model is None or not model.movable:
    return False
  try:
    gs = grasps.grasp_set(model)
  except ValueError:
    return False
  if gs.kind != "box" or len(gs.points) != 1:
    return False
  # The grasp pinches the object's short axis: its long axis is the other horizontal one.
  long_half = _long_half(model, float(gs.axes[0]))
  return long_half > float(min(site.size[0], site.size[1]))


def _long_half(model, pinch_angle: float) -> float:
  """Half-extent of the object's collision boxes along the horizontal axis across the pinch."""
  across = np.array([-math.sin(pinch_angle), math.cos(pinch_angle), 0.0])
  extent = 0.0
  for g in model.geoms:
    if not g.collide or g.type != "box":
      continue
    centre = np.asarray(g.pos, float)
    extent = max(extent, abs(float(centre @ across)) + float(np.abs(across) @ np.asarray(g.size)))
  return extent


def slot_place_skill(scene, obj: str, region: str, target_key: str = "goal_target",
                     config: ExpertConfig = ExpertConfig()) -> MoveSkill:
  """Picks `obj`, turns it onto `region`'s long axis and stands it in `region` (module docstring).

  Args:
    scene: the task's `Scene`.
    obj: a movable object with a single box grasp.
    region: a region site of a fixture (its orientation is the fixture's).
    target_key: observation stem of the region (`privileged/<target_key>_pos/_size`).
    config: `ExpertConfig` (gains, speed range).

  Raises:
    ValueError: `obj` has no single box grasp, or `region` is not a fixture's site.
  """
  gs = grasps.grasp_set(scene.object_models[obj])
  site = scene.sites.get(region)
  if gs.kind != "box" or len(gs.points) != 1:
    raise ValueError(f"{scene.problem.source}: {obj!r} needs one box grasp, has {gs.kind} x "
                     f"{len(gs.points)}")
  if site is None or site.parent is None:
    raise ValueError(f"{scene.problem.source}: {region!r} is not a region site of a fixture")
  fixture = site.parent
  narrow = 0 if site.size[0] <= site.size[1] else 1  # the slot's narrow axis, fixture frame
  up = jnp.array([0.0, 0.0, 1.0])

  def grasp_pose(obs):
    points, axes = grasps.candidate_grasps(gs, obs[f"privileged/{obj}_pos"],
                                           obs[f"privileged/{obj}_quat"])
    return points[0], grasps.hand_yaw_for_axis(axes[0])

  def prepare(obs, key):  # [grasp hand yaw, place hand yaw]
    del key
    yaw_g = grasp_pose(obs)[1]
    rot = grasps.quat_xyzw_to_mat(obs[f"privileged/{fixture}_quat"])
    n = rot[:, narrow]
    # Fingers along the narrow axis, in the grasps' yaw range (`grasps.hand_yaw_for_axis`): the
    # other of the two equivalent yaws would be nearer the wrist's limit.
    yaw_p = grasps.hand_yaw_for_axis(jnp.arctan2(n[1], n[0]))
    return jnp.stack([yaw_g, yaw_p])

  def slot(obs, carry, height):
    """Grip-site target that puts the object's origin `height` above the slot's floor centre,
    with the object's offset from the grip site as it was when the move started (a pinched book
    hangs a little off-centre or tilted; its origin, not the hand, must meet the slot)."""
    centre = obs[f"privileged/{target_key}_pos"]
    floor = centre[2] - obs[f"privileged/{target_key}_size"][2]
    held = carry.entry_aux  # object origin - grip site
    origin_z = floor + height - gs.bottom_z  # the object's lowest point `height` above the floor
    return jnp.concatenate([centre[:2] - held[:2], (origin_z - held[2])[None]])

  def approach(obs, carry):
    return grasp_pose(obs)[0] + PREGRASP * up, poses.down_quat(carry.memo[0])

  def descend(obs, carry):
    return grasp_pose(obs)[0], poses.down_quat(carry.memo[0])

  def over(obs, carry):
    return slot(obs, carry, CARRY_ABOVE), poses.down_quat(carry.memo[1])

  def lower(obs, carry):
    return slot(obs, carry, HOVER), poses.down_quat(carry.memo[1])

  def inside(obs):  # the object's origin in the region box (fixture frame), as LIBERO's In
    rot = grasps.quat_xyzw_to_mat(obs[f"privileged/{fixture}_quat"])
    d = rot.T @ (obs[f"privileged/{obj}_pos"] - obs[f"privileged/{target_key}_pos"])
    half = obs[f"privileged/{target_key}_size"]
    return jnp.all(jnp.abs(d[:2]) < half[:2]) & (d[2] > -half[2] - 0.01) & (d[2] < half[2])

  moves = (
    Move("approach", approach, OPEN, 0.01, 0.1, max_steps=120),
    Move("descend", descend, OPEN, 0.005, 0.06, max_steps=60, speed=0.45),
    Move("pinch", hold_entry, CLOSE, min_steps=PINCH_STEPS, max_steps=PINCH_STEPS, speed=0.2),
    Move("lift", rise_from_entry(LIFT), CLOSE, 0.015, 0.1, max_steps=60, speed=0.6),
    Move("carry", over, CLOSE, 0.01, 0.08, max_steps=160, speed=0.6),
    # Square up over the slot with the offset measured after the carry (6 mm of clearance each
    # side of a 2.9 cm book in the 4.1 cm slot), then straight down.
    Move("align", over, CLOSE, 0.003, 0.04, max_steps=50, speed=0.25),
    Move("lower", lower, CLOSE, 0.004, 0.05, max_steps=80, speed=0.3),
    Move("release", hold_entry, OPEN, min_steps=RELEASE_STEPS, max_steps=RELEASE_STEPS, speed=0.2),
    Move("rise", rise_from_entry(RISE), OPEN, 0.02, 0.2, max_steps=40),
  )
  aux = lambda obs: obs[f"privileged/{obj}_pos"] - obs["eef_pos"]
  return MoveSkill(f"slot_place:{obj}", moves, inside, aux=aux, prepare=prepare, config=config)
