"""Privileged-state scripted pick-and-place expert: a batched finite-state machine in JAX.

  expert = make_expert(env)                     # a LiberoTaskEnv (reads its static task facts)
  carry = expert.init(obs, key)                 # obs: dict of [B, ...] arrays
  carry, action, extras = expert.step(carry, obs, key)   # action [B, 7] in [-1, 1]
  carry, action = expert(carry, obs, key)       # the `mjx_envs.rollout.Policy` protocol

Only the observation dict drives it (`privileged/<object>_pos/_quat`, `privileged/goal_target_pos`,
`eef_pos`, `eef_quat`, `gripper_qpos`), so it runs inside an evaluation `lax.scan` next to learned
policies. From the env it takes static facts only: which object the goal moves and where to
(`On`/`In` of the first goal predicate), and the objects' shapes (`grasps.grasp_set`).

Phases per world (`PHASES`): approach above the grasp (gripper open, wrist turned to the grasp
yaw) -> descend -> close -> lift -> carry above the place target -> lower -> release -> retreat. The
grasp candidate (bowl wall / box axis) is chosen once, by `init`, by finger clearance
(`grasps.score_grasps`); its target pose is then recomputed every step from the live object pose,
and the carry targets use the live object-to-hand offset, so slip in the hand is corrected (a
neck-pinched bottle, which swings under the hand, is carried with the hand over the place). A lost
object (too far from the fingers while lifting or carrying) sends the world back to `approach`.

Motion is a saturated proportional law on the OSC_POSE deltas (action 1 = 5 cm / 0.5 rad per
step): with gain 1 the controller's goal is the target itself once within 5 cm, and the action's
norm is capped per phase and rate-limited per step, so trajectories are smooth straight lines.
Per-episode randomness from the `init` key (heights, speed, place offset, gripper timing, the scale
of a small Ornstein-Uhlenbeck drift on free-space moves) is kept in the carry; the step key drives
the drift.

Safety: every target is kept within `ExpertConfig.max_reach` of the shoulder (an object knocked out
of the workspace must not stretch the arm into the OSC's singularity), and a world whose
observation is not finite gets `SAFE_ACTION` and keeps its carry, so the expert never emits NaN.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from flax import struct
import jax
import jax.numpy as jnp

from mjx_envs.experts import grasps, obstacles, poses
from mjx_envs.experts.config import (
  APPROACH, CARRY, CLOSE, DESCEND, GRASP, LIFT, LOWER, OPEN, RELEASE, RETREAT, ExpertConfig)
from mjx_envs.experts.spec import TaskSpec, task_spec

# Sent to a world whose observation is not finite: arm still, gripper open (the settle action).
SAFE_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, OPEN)

# `extras["done"]`: retreating and within this distance of the retreat point, or this long in it.
RETREAT_DONE_DISTANCE = 0.02  # m
RETREAT_DONE_STEPS = 30
# A fixture part whose top lies within this far above an `On` region site's face is what the
# object rests on there (`ScriptedExpert._support_top`) [m].
SUPPORT_BAND = 0.05


def guard_non_finite(obs: dict[str, jax.Array], old_carry: Any, new_carry: Any,
                     action: jax.Array) -> tuple[Any, jax.Array, jax.Array]:
  """The NaN guard of one world's expert step: when any float in `obs` is not finite (the
  physics blew up), `SAFE_ACTION` replaces `action` [7] and `old_carry` is kept, so an expert
  never emits NaN and a NaN never enters its carry.

  Returns:
    (carry, action [7], finite []: bool).
  """
  floats = [x for x in jax.tree.leaves(obs) if jnp.issubdtype(x.dtype, jnp.floating)]
  finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in floats]))
  action = jnp.where(finite, action, jnp.asarray(SAFE_ACTION, jnp.float32))
  carry = jax.tree.map(lambda new, old: jnp.where(finite, new, old), new_carry, old_carry)
  return carry, action, finite


@struct.dataclass
class ExpertCarry:
  """Per-world state of the machine (leading [B] axis in the batched API)."""

  phase: jax.Array  # [] int32, index into PHASES
  t_phase: jax.Array  # [] int32 steps spent in the phase
  t: jax.Array  # [] int32 steps since init
  candidate: jax.Array  # [] int32 chosen grasp candidate
  prev_action: jax.Array  # [6] last arm action (rate limiting)
  drift: jax.Array  # [3] OU state
  integral: jax.Array  # [3] integrated position error of the precise phases [m]
  hold_xy: jax.Array  # [2] xy held while lifting / retreating
  hold_quat: jax.Array  # [4] xyzw hand orientation kept while the object is held
  hold_pos: jax.Array  # [3] grip-site position held while the fingers close
  carry_bottom: jax.Array  # [] object-bottom height for the carry; retreat height [m]
  regrasps: jax.Array  # [] int32
  prev_opening: jax.Array  # [] finger opening (qpos magnitude) at the previous step [m]
  squeezed: jax.Array  # [] int32 consecutive steps with the pads stopped on the object
  # Episode parameters (drawn on the first step).
  pregrasp_height: jax.Array
  grasp_dz: jax.Array
  speed: jax.Array
  extra_clearance: jax.Array
  place_offset: jax.Array  # [2]
  close_steps: jax.Array
  release_steps: jax.Array
  drift_scale: jax.Array


def _uniform(key, lo_hi, randomize):
  lo, hi = lo_hi
  if not randomize:
    return jnp.asarray(0.5 * (lo + hi), jnp.float32)
  return jax.random.uniform(key, (), jnp.float32, lo, hi)


class ScriptedExpert:
  """The batched pick-and-place machine of one task (see the module docstring).

  Args:
    spec: the task's static facts (`task_spec(env)`).
    config: an `ExpertConfig`.
  """

  def __init__(self, spec: TaskSpec, config: ExpertConfig = ExpertConfig()):
    self.spec, self.config = spec, config

  # ---- observation reading ---------------------------------------------------------------------

  def _obj(self, obs):
    return obs[f"privileged/{self.spec.obj}_pos"], obs[f"privileged/{self.spec.obj}_quat"]

  def _obstacles(self, obs) -> jax.Array:
    """[M, 9] obstacles of one world (`obstacles.ObstacleTable.assemble`)."""
    return self.spec.obstacles.assemble(obs)

  def grasp_scores(self, obs, obj_pos, points, axes, closed: bool = False) -> jax.Array:
    """[K] scores (`obstacles.score_grasps`) of grasp candidates `points` [K, 3] / `axes` [K] on
    the object with its origin at `obj_pos` [3], against this world's obstacles and hand.

    `closed`: score the hand with its fingers already closed on the object (at the place,
    `place_grasp.PlaceAwareGrasp`): the extra cost of an open pad's descent column near a sliding
    part (`score_grasps(sliding=...)`) is left out, since the pads sit at the object's wall.
    """
    s = self.spec
    # The carry direction only matters for a neck pinch (`GraspSet.pendulum`): the place xy
    # does not depend on the grasp height, so 0 stands in for it.
    return obstacles.score_grasps(s.grasp, points, axes, obj_pos, self._obstacles(obs),
                                  poses.hand_yaw(obs["eef_quat"]), jnp.asarray(s.shoulder),
                                  toward=self.place_target(obs, 0.0)[0],
                                  sliding=None if closed else s.obstacles.sliding)

  def place_target(self, obs, grasp_local_z):
    """(xy [2], z [] of the object origin) where the object is let go."""
    s, c = self.spec, self.config
    target = obs[f"privileged/{s.target_key}_pos"]
    size = obs[f"privileged/{s.target_key}_size"]
    gs = s.grasp
    xy = target[:2]
    if s.relation == "On" and s.target_is_object:
      z = target[2] + s.target_top - gs.bottom_z + c.place_hover
    elif s.relation == "On" and any(s.band_offset):  # a tilted site: the band's axis
      band = jnp.asarray(s.band_offset, jnp.float32)
      xy = xy + band[:2]
      z = target[2] + band[2] - gs.bottom_z + c.place_hover
    elif s.relation == "On":  # a region site: rest on what stands there (at least its top face)
      top = self._support_top(obs, xy, target[2] + size[2])
      z = top - gs.bottom_z + c.place_hover
      xy = self._toward_shoulder(xy, z + float(gs.points[0, 2]), size)
    else:
      # In a region: as low as the palm may go above the region's top (a basket's walls), but
      # with the origin inside the region.
      top = target[2] + size[2]
      palm_z = top + c.container_palm_clearance - grasps.PALM_ABOVE_SITE
      z = jnp.minimum(palm_z - grasp_local_z, top - 0.02)
    return xy, z

  def _support_top(self, obs, xy, site_top):
    """Height [] the object comes to rest on at `xy` [2] of a region site whose top face is at
    `site_top`: the highest fixture part whose footprint holds `xy` and whose top lies within
    `SUPPORT_BAND` above the face, else the face. A stove's cook region sits 1.8 cm inside the
    stove's body: lowered to the region's face, a moka pot stood on the body, the `placed`
    check never held, and the lower kept pressing for its whole time limit while the live
    hand offset chased the pot tipping in the pinch (LIBERO-10 task 8: the first pot fell over
    on release, 13 of 50 states on an H200)."""
    rows = self._obstacles(obs)[len(self.spec.obstacles.objects):]
    if rows.shape[0] == 0:
      return site_top
    under = obstacles.distance(xy, rows) <= 0.0
    near = (rows[:, 8] > site_top) & (rows[:, 8] < site_top + SUPPORT_BAND)
    return jnp.maximum(site_top, jnp.max(jnp.where(under & near, rows[:, 8], -jnp.inf)))

  def _toward_shoulder(self, xy, site_z, size):
    """Place xy [2] on a level region site moved towards the shoulder when the flange (hand
    pointing down, grip site at `site_z`) would be beyond `config.place_reach_comfort`; by at most
    the site's smaller half-size less the object's radius and `config.place_edge_margin`, so
    the object's origin stays inside the site (`On` checks the origin)."""
    s, c = self.spec, self.config
    shoulder = jnp.asarray(s.shoulder)
    flange = jnp.concatenate([xy, jnp.reshape(site_z + grasps.FLANGE_ABOVE_SITE, (1,))])
    excess = jnp.linalg.norm(flange - shoulder) - c.place_reach_comfort
    room = jnp.maximum(jnp.minimum(size[0], size[1]) - s.obj_radius - c.place_edge_margin, 0.0)
    toward = shoulder[:2] - xy
    toward = toward / jnp.maximum(jnp.linalg.norm(toward), 1e-6)
    return xy + jnp.clip(excess, 0.0, room) * toward

  # ---- API -------------------------------------------------------------------------------------

  def init_single(self, obs: dict[str, jax.Array], key: jax.Array | None = None) -> ExpertCarry:
    """The carry of one world at the start of an episode.

    Draws the episode's parameters from `key` (their midpoints when `key` is None or
    `config.randomize` is off) and chooses the grasp candidate from the current (settled) scene.
    """
    c, s = self.config, self.spec
    r = c.randomize and key is not None
    k = jax.random.split(key if key is not None else jax.random.PRNGKey(0), 8)
    jitter = c.place_jitter_in if s.relation == "In" else c.place_jitter_on
    if r:
      radius = jitter * jnp.sqrt(jax.random.uniform(k[4]))
      angle = jax.random.uniform(k[5], (), jnp.float32, 0.0, 2 * math.pi)
      offset = radius * jnp.stack([jnp.cos(angle), jnp.sin(angle)])
      close = jax.random.randint(k[6], (), *c.close_steps)
      release = jax.random.randint(k[7], (), *c.release_steps)
    else:
      offset = jnp.zeros(2, jnp.float32)
      close = jnp.asarray(c.close_steps[1] - 1, jnp.int32)
      release = jnp.asarray(c.release_steps[1] - 1, jnp.int32)
    obj_pos, obj_quat = self._obj(obs)
    points, axes = grasps.candidate_grasps(s.grasp, obj_pos, obj_quat)
    scores = self.grasp_scores(obs, obj_pos, points, axes)
    zi, zf = jnp.zeros((), jnp.int32), jnp.zeros((), jnp.float32)
    return ExpertCarry(
      phase=zi, t_phase=zi, t=zi, candidate=jnp.argmax(scores).astype(jnp.int32),
      prev_action=jnp.zeros(6, jnp.float32), drift=jnp.zeros(3, jnp.float32),
      integral=jnp.zeros(3, jnp.float32),
      hold_xy=jnp.zeros(2, jnp.float32), hold_quat=jnp.array([1.0, 0.0, 0.0, 0.0]),
      hold_pos=jnp.zeros(3, jnp.float32),
      carry_bottom=zf, regrasps=zi, prev_opening=zf, squeezed=zi,
      pregrasp_height=_uniform(k[0], c.pregrasp_height, r),
      grasp_dz=_uniform(k[1], c.grasp_dz, r),
      speed=_uniform(k[2], c.speed, r),
      extra_clearance=_uniform(k[3], c.extra_clearance, r),
      place_offset=offset.astype(jnp.float32), close_steps=close.astype(jnp.int32),
      release_steps=release.astype(jnp.int32),
      drift_scale=jnp.asarray(c.drift_std if r else 0.0, jnp.float32))

  def _within_reach(self, target):
    """`target` [3] (grip site) pulled onto the sphere of `config.max_reach` around the shoulder.

    Measured on the flange (`grasps.FLANGE_ABOVE_SITE` above the grip site, hand pointing down).
    An object knocked out of the workspace (LIBERO-Object alphabet soup, state 3: ejected to
    0.97 m from the robot) otherwise drew the arm to full extension while approaching it, where
    the OSC's task-space inertia is singular and the physics went NaN (flange 0.83 m from the
    shoulder).
    """
    up = jnp.array([0.0, 0.0, grasps.FLANGE_ABOVE_SITE])
    shoulder = jnp.asarray(self.spec.shoulder)
    rel = target + up - shoulder
    dist = jnp.linalg.norm(rel)
    scale = jnp.minimum(1.0, self.config.max_reach / jnp.maximum(dist, 1e-9))
    return shoulder + rel * scale - up

  def _carry_bottom(self, obs, start_xy, place_xy, place_bottom, extra):
    """Object-bottom height that clears obstacles near the straight carry path and the target."""
    tallest = obstacles.tallest_near_path(start_xy, place_xy, self._obstacles(obs),
                                          self.config.path_margin)
    return jnp.maximum(place_bottom, tallest) + self.config.carry_clearance + extra

  def step_single(self, carry: ExpertCarry, obs: dict[str, jax.Array], key: jax.Array):
    """One control step of one world: `(carry, action [7], extras)`.

    A world whose observation is not finite (its physics blew up) gets `SAFE_ACTION` and keeps its
    last carry: the expert never emits NaN, and a NaN never enters the carry (`extras["finite"]`
    says which worlds were affected).
    """
    new_carry, action, extras = self._step(carry, obs, key)
    new_carry, action, finite = guard_non_finite(obs, carry, new_carry, action)
    return new_carry, action, {**extras, "finite": finite}

  def _step(self, carry: ExpertCarry, obs: dict[str, jax.Array], key: jax.Array):
    c, s = self.config, self.spec
    drift_key = key

    eef = obs["eef_pos"]
    obj_pos, obj_quat = self._obj(obs)
    points, axes = grasps.candidate_grasps(s.grasp, obj_pos, obj_quat)
    grasp_pt = points[carry.candidate] + jnp.array([0.0, 0.0, 1.0]) * carry.grasp_dz
    grasp_yaw = grasps.hand_yaw_for_axis(axes[carry.candidate])
    grasp_quat = poses.grasp_quat(grasp_yaw, axes[carry.candidate],
                             jnp.asarray(s.grasp.tilts)[carry.candidate])
    grasp_local_z = float(s.grasp.points[0, 2])  # same height for every candidate
    place_xy, place_z = self.place_target(obs, grasp_local_z)
    place_xy = place_xy + carry.place_offset
    offset = eef - obj_pos  # live object-to-hand offset (meaningful while held)
    # The place targets correct for slip in the hand through that offset. A neck-pinched bottle
    # (`GraspSet.pendulum`) swings under the hand instead: moving the hand against the swing pumps
    # it (LIBERO-Goal task 9 swung +-2 cm for 100+ steps above the rack), so the hand itself goes
    # over the place point and the hanging bottle settles below it.
    place_dxy = jnp.zeros(2, offset.dtype) if s.grasp.pendulum else offset[:2]
    obj_bottom = obj_pos[2] + s.grasp.bottom_z
    # Pre-grasp up the (tilted) tool axis: the last approach runs along the pinched wall.
    tilt = jnp.asarray(s.grasp.tilts)[carry.candidate]
    pre = grasp_pt + carry.pregrasp_height * grasps.tool_up(axes[carry.candidate], tilt)

    phase, tp = carry.phase, carry.t_phase
    lost = jnp.linalg.norm(grasp_pt - eef) > c.lost_distance
    rot_err_grasp = poses.rotation_error(grasp_quat, obs["eef_quat"])
    yaw_err = jnp.linalg.norm(rot_err_grasp)

    # ---- transitions (evaluated on the current observation) ----
    err_pre = pre - eef
    at_pre = ((jnp.linalg.norm(err_pre[:2]) < c.approach_xy_tol)
              & (jnp.abs(err_pre[2]) < c.approach_z_tol) & (yaw_err < c.yaw_tol))
    err_g = grasp_pt - eef
    box = s.grasp.kind == "box"  # static: one program per task
    settle = c.box_settled_action if box else c.settled_action
    at_grasp = ((jnp.linalg.norm(err_g[:2]) < c.grasp_xy_tol) & (jnp.abs(err_g[2]) < c.grasp_z_tol)
                & (jnp.linalg.norm(carry.prev_action[:3]) < settle))
    lifted = obj_bottom > carry.carry_bottom - 0.02
    # Settled above the place: close in xy and no longer commanding a horizontal move (the object
    # would otherwise keep its momentum into the descent).
    above_place = ((jnp.linalg.norm(obj_pos[:2] - place_xy) < c.place_xy_tol)
                   & (jnp.linalg.norm(carry.prev_action[:2]) < c.settled_action))
    placed = obj_pos[2] < place_z + c.place_z_tol

    nxt = phase
    nxt = jnp.where((phase == APPROACH) & (at_pre | (tp >= c.approach_steps)), DESCEND, nxt)
    nxt = jnp.where((phase == DESCEND) & (at_grasp | (tp >= c.descend_steps)), GRASP, nxt)
    # Closing ends once the pads have stopped on the object for `close_steps` steps; fingers
    # that closed on nothing start the grasp over.
    opening = 0.5 * (obs["gripper_qpos"][0] - obs["gripper_qpos"][1])
    half_width = jnp.asarray(s.grasp.half_widths)[carry.candidate]
    stopped = jnp.abs(opening - carry.prev_opening) < 2e-4
    touching = opening < half_width + 0.002
    squeezed = jnp.where((phase == GRASP) & stopped & touching, carry.squeezed + 1, 0)
    missed = (phase == GRASP) & (opening < 0.5 * half_width) & stopped
    gripped = (squeezed >= carry.close_steps) | (tp >= c.grasp_steps)
    nxt = jnp.where((phase == GRASP) & gripped & ~missed, LIFT, nxt)
    nxt = jnp.where(missed, APPROACH, nxt)
    nxt = jnp.where((phase == LIFT) & (lifted | (tp >= c.lift_steps)), CARRY, nxt)
    nxt = jnp.where((phase == CARRY) & (above_place | (tp >= c.carry_steps)), LOWER, nxt)
    nxt = jnp.where((phase == LOWER) & (placed | (tp >= c.lower_steps)), RELEASE, nxt)
    nxt = jnp.where((phase == RELEASE) & (tp >= carry.release_steps), RETREAT, nxt)
    # A held object that left the fingers (slipped, knocked off): open and start over.
    dropped = ((phase == LIFT) | (phase == CARRY) | (phase == LOWER)) & (tp > 2) & lost
    dropped = dropped | missed
    nxt = jnp.where(dropped, APPROACH, nxt)
    entered = nxt != phase
    tp = jnp.where(entered, 0, tp + 1)
    # Carry height and the xy held while lifting are fixed when the lift starts.
    start_lift = entered & (nxt == LIFT)
    place_bottom = place_z + s.grasp.bottom_z
    carry_bottom = jnp.where(
      start_lift,
      self._carry_bottom(obs, obj_pos[:2], place_xy, jnp.maximum(place_bottom, obj_bottom),
                         carry.extra_clearance),
      carry.carry_bottom)
    hold_xy = jnp.where(start_lift, eef[:2], carry.hold_xy)
    # The fingers close around the pose the descent reached (not pushing further down).
    start_grasp = entered & (nxt == GRASP)
    hold_pos = jnp.where(start_grasp, eef, carry.hold_pos)
    # While held, the object turns with the hand: a grasp orientation recomputed from the object's
    # pose would chase itself, so the orientation is frozen when the fingers start to close.
    hold_quat = jnp.where(entered & (nxt == GRASP), grasp_quat, carry.hold_quat)
    # Retreat to a fixed point above the release pose (a moving target would stretch the arm).
    start_retreat = entered & (nxt == RETREAT)
    hold_xy = jnp.where(start_retreat, eef[:2], hold_xy)
    carry_bottom = jnp.where(start_retreat, eef[2] + carry.pregrasp_height, carry_bottom)
    phase = nxt

    # ---- targets of the (new) phase ----
    # Approach: rise first when low and far (after a lost grasp), then go over and down.
    far_low = (jnp.linalg.norm(err_pre[:2]) > 0.03) & (eef[2] < pre[2] - 0.03)
    approach_t = jnp.where(far_low, jnp.concatenate([eef[:2], pre[2:]]), pre)
    lift_t = jnp.concatenate([hold_xy, (carry_bottom - s.grasp.bottom_z + offset[2])[None]])
    # Close to the place the carry already sinks to `slow_zone` above the release height.
    near_place = jnp.linalg.norm(obj_pos[:2] - place_xy) < c.near_place
    carry_level = carry_bottom - s.grasp.bottom_z
    carry_z = jnp.where(near_place, jnp.minimum(carry_level, place_z + c.slow_zone), carry_level)
    carry_t = jnp.concatenate([place_xy + place_dxy, (carry_z + offset[2])[None]])
    lower_t = jnp.concatenate([place_xy + place_dxy, (place_z + offset[2])[None]])
    release_t = eef
    retreat_t = jnp.concatenate([hold_xy, carry_bottom[None]])
    # Descents pause while the hand is off to the side (at full reach the arm drifts while going
    # down; coming down off-centre hooks a pad on the bowl's rim).
    off_g = jnp.linalg.norm(grasp_pt[:2] - eef[:2]) > c.descend_xy_gate
    descend_t = jnp.where(off_g, jnp.concatenate([grasp_pt[:2], eef[2:]]), grasp_pt)
    off_p = jnp.linalg.norm(lower_t[:2] - eef[:2]) > c.descend_xy_gate
    lower_t = jnp.where(off_p, jnp.concatenate([lower_t[:2], eef[2:]]), lower_t)
    targets = jnp.stack([approach_t, descend_t, hold_pos, lift_t, carry_t, lower_t, release_t,
                         retreat_t])
    target = self._within_reach(targets[phase])
    free = (phase == APPROACH) | (phase == LIFT) | (phase == CARRY) | (phase == RETREAT)
    # Descents run at full speed until `slow_zone` above their end, then slowly.
    far_above = (eef[2] - target[2]) > c.slow_zone
    fast = free | (((phase == DESCEND) | (phase == LOWER)) & far_above)
    held_phase = (phase == LIFT) | (phase == CARRY) | (phase == LOWER)
    top_speed = jnp.where(held_phase, c.held_speed, c.max_speed) * carry.speed
    cap = jnp.where(fast, top_speed, c.slow_speed)
    cap = jnp.where((phase == GRASP) | (phase == RELEASE), 0.2, cap)
    err = target - eef
    # Integral action only once close (no wind-up while still travelling), reset per phase.
    precise = (phase == DESCEND) | (phase == LOWER)
    integral = jnp.where(entered, 0.0, carry.integral)
    near = jnp.abs(err) < c.integral_zone
    integral = jnp.where(precise & near, integral + c.integral_gain * err, integral)
    integral = jnp.where(precise, jnp.clip(integral, -c.integral_limit, c.integral_limit), 0.0)
    gain = jnp.where(precise | (phase == GRASP), c.precise_gain, c.pos_gain)
    a_pos = gain * (err + integral) / c.max_dpos
    # Straight lines in free space (one norm cap); on the way down to a grasp or a place the
    # horizontal correction keeps its own budget so it is not starved by the descent.
    a_split = jnp.concatenate([poses.cap_norm(a_pos[:2], c.slow_speed),
                               poses.cap_norm(a_pos[2:], cap)])
    a_pos = jnp.where(precise, a_split, poses.cap_norm(a_pos, cap))

    # Wrist: the live grasp orientation until the fingers close, then the frozen one (turning
    # while the fingers open would drag the released object along).
    holding = phase >= GRASP
    rot_err = jnp.where(holding, poses.rotation_error(hold_quat, obs["eef_quat"]), rot_err_grasp)
    a_rot = poses.cap_norm(c.rot_gain * rot_err / c.max_drot, c.max_rot_speed)

    # Smoothness: rate-limit the arm action, and add the OU drift on free-space moves.
    noise = jax.random.normal(drift_key, (3,))
    innovation = math.sqrt(1 - c.drift_decay**2) * carry.drift_scale * noise
    drift = c.drift_decay * carry.drift + innovation
    a_arm = jnp.concatenate([a_pos + jnp.where(free, drift, 0.0), a_rot])
    if box:  # hold still while the pads close on a box (see `ExpertConfig.box_settled_action`)
      a_arm = jnp.where(phase == GRASP, 0.0, a_arm)
    held = (phase == LIFT) | (phase == CARRY) | (phase == LOWER)
    delta = jnp.where(held, c.max_action_delta_held, c.max_action_delta)
    a_arm = carry.prev_action + jnp.clip(a_arm - carry.prev_action, -delta, delta)
    a_arm = jnp.clip(a_arm, -1.0, 1.0)
    closed = (phase == GRASP) | (phase == LIFT) | (phase == CARRY) | (phase == LOWER)
    grip = jnp.where(closed, CLOSE, OPEN)
    # Slow final approach of the pads (see `ExpertConfig.close_slow_margin`).
    slow = (phase == GRASP) & (opening < half_width + c.close_slow_margin) & ~touching
    pulse_on = jnp.mod(tp, c.close_pulse_period) == 0
    grip = jnp.where(slow & ~pulse_on, 0.0, grip)
    action = jnp.concatenate([a_arm, grip[None]]).astype(jnp.float32)

    carry = carry.replace(
      phase=phase.astype(jnp.int32), t_phase=tp.astype(jnp.int32), t=carry.t + 1,
      prev_action=a_arm, drift=drift, integral=integral, hold_xy=hold_xy, hold_quat=hold_quat,
      hold_pos=hold_pos,
      carry_bottom=carry_bottom,
      regrasps=carry.regrasps + dropped.astype(jnp.int32), prev_opening=opening,
      squeezed=squeezed.astype(jnp.int32))
    # Done (for `sequence.SequenceExpert`): the retreat has reached its point above the release.
    done = (phase == RETREAT) & ((jnp.linalg.norm(retreat_t - eef) < RETREAT_DONE_DISTANCE)
                                 | (tp >= RETREAT_DONE_STEPS))
    extras = {"phase": carry.phase, "regrasps": carry.regrasps, "candidate": carry.candidate,
              "done": done}
    return carry, action, extras

  # ---- batched API -----------------------------------------------------------------------------

  def init(self, obs: dict[str, jax.Array], key: jax.Array | None = None) -> ExpertCarry:
    """Batched `init_single`: obs leaves carry a leading [B] axis; `key` is one PRNG key."""
    batch = jax.tree.leaves(obs)[0].shape[0]
    if key is None:
      return jax.vmap(self.init_single)(obs)
    return jax.vmap(self.init_single)(obs, jax.random.split(key, batch))

  def step(self, carry: ExpertCarry, obs: dict[str, jax.Array], key: jax.Array):
    """Batched step: `(carry, action [B, 7], extras {name: [B]})`; `key` is one PRNG key."""
    batch = jax.tree.leaves(obs)[0].shape[0]
    return jax.vmap(self.step_single)(carry, obs, jax.random.split(key, batch))

  def __call__(self, carry: ExpertCarry, obs: dict[str, jax.Array], key: jax.Array):
    """`mjx_envs.rollout.Policy` protocol: `(carry, action [B, 7])`."""
    carry, action, _ = self.step(carry, obs, key)
    return carry, action


def make_expert(env: Any, config: ExpertConfig | None = None, **overrides: Any) -> ScriptedExpert:
  """The scripted expert of a task env.

  Args:
    env: a `LiberoTaskEnv` (wrappers are unwrapped) whose observations include `privileged/...`.
    config: an `ExpertConfig` (default: `ExpertConfig()`).
    **overrides: config fields to replace, e.g. `randomize=False`.

  Returns:
    A `ScriptedExpert` with batched `init(obs)` and `step(carry, obs, key)`.

  Raises:
    ValueError: a goal the expert cannot do (see `task_spec`), or an env config whose OSC action
      scale differs from the expert's.
  """
  base, config = expert_config_for(env, config, **overrides)
  return ScriptedExpert(task_spec(base), config)


def expert_config_for(env: Any, config: ExpertConfig | None = None, **overrides: Any):
  """(the unwrapped env, `config` with `overrides`), checked against the env's OSC action scale.

  Raises:
    ValueError: the env's OSC action scale differs from the expert's.
  """
  config = dataclasses.replace(config or ExpertConfig(), **overrides)
  base = getattr(env, "unwrapped", env)
  osc = getattr(getattr(base, "config", None), "osc", None)
  if osc is not None and (abs(osc.max_dpos - config.max_dpos) > 1e-9
                          or abs(osc.max_drot - config.max_drot) > 1e-9):
    raise ValueError(f"env OSC scale ({osc.max_dpos} m, {osc.max_drot} rad) differs from the "
                     f"expert's ({config.max_dpos} m, {config.max_drot} rad)")
  return base, config
