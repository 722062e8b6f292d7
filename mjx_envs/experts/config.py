"""The scripted expert's phases and its `ExpertConfig` (gains, thresholds, randomisation)."""

from __future__ import annotations

import dataclasses

PHASES = ("approach", "descend", "grasp", "lift", "carry", "lower", "release", "retreat")
APPROACH, DESCEND, GRASP, LIFT, CARRY, LOWER, RELEASE, RETREAT = range(len(PHASES))
OPEN, CLOSE = -1.0, 1.0


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
  """Gains, thresholds and randomisation ranges of the scripted expert (lengths in m)."""

  # OSC_POSE action scale (must match the env's controller config).
  max_dpos: float = 0.05
  max_drot: float = 0.5
  # Proportional gains: action = gain * error / scale (gain 1: the OSC goal is the target).
  pos_gain: float = 1.0
  rot_gain: float = 1.0
  # Gain on the way down to a grasp or a place: near full reach the OSC settles up to ~1 cm short
  # of its goal (and a rim grasp needs a few mm); gain 2 halves that and stays well damped
  # (damping ratio ~0.7 with the OSC's critically damped kp 150).
  precise_gain: float = 2.0
  # Action-norm caps: free-space moves (times the episode's speed factor), descents, rotation.
  max_speed: float = 1.0
  slow_speed: float = 0.45
  slow_zone: float = 0.05  # descents slow down this far above their end [m]
  near_place: float = 0.02  # object this close (xy) to its place: the carry starts to sink [m]
  descend_xy_gate: float = 0.01  # descents hold their height while this far off in xy [m]
  held_speed: float = 0.75  # action-norm cap while an object is held (times the episode speed)
  max_rot_speed: float = 0.6
  # Largest change of the arm action per step (smoothness); gentler while holding, because the
  # object's inertia pivots it in the pinch.
  max_action_delta: float = 0.25
  max_action_delta_held: float = 0.12
  # A slow integral on top of `precise_gain` removes the rest of that offset; it only integrates
  # errors below `integral_zone` (no wind-up while travelling) and stays below `integral_limit`.
  integral_gain: float = 0.05  # per step
  integral_limit: float = 0.008  # m
  integral_zone: float = 0.01  # m: per-axis error below which the error is integrated
  # Phase thresholds.
  approach_xy_tol: float = 0.012
  approach_z_tol: float = 0.02
  yaw_tol: float = 0.08  # rad, of the whole orientation error
  grasp_xy_tol: float = 0.004  # both pads must reach a bowl's wall together
  grasp_z_tol: float = 0.006
  place_xy_tol: float = 0.008
  place_z_tol: float = 0.004
  lost_distance: float = 0.03  # grasp point this far from the grip site while held: lost
  settled_action: float = 0.12  # horizontal action norm below which a move counts as finished
  # Box grasps (cartons, cans, bottles; not bowl rims): the descent must have all but stopped
  # before the fingers close, and the arm is then held still (zero OSC delta) while they close.
  # A 0.1 kg box pinched by pads (friction 2) that still slide along its faces at ~1 mm/step is
  # whipped over by the pad friction: on LIBERO-Object's upright orange-juice carton the hand's
  # last correction of 2-3 mm toppled it on contact in 2 of 4 episodes (states 0-3; with the hold
  # at least 3 of 4 succeed). A bowl rim keeps the active hold (`precise_gain`): both pads must
  # meet its 1 cm wall together.
  box_settled_action: float = 0.04
  # Closing: the fingers carry 1 kg of armature each (robosuite's), so pads arriving at full
  # speed kick a 58 g bowl off its support. They close at full speed until `close_slow_margin`
  # from the object, then with the command pulsed on one step in `close_pulse_period`.
  close_slow_margin: float = 0.012
  close_pulse_period: int = 3
  grasp_steps: int = 24  # closing gives up after this many steps
  # Phase time limits [control steps]: move on when a target is not reached (e.g. a contact).
  approach_steps: int = 80
  descend_steps: int = 40
  lift_steps: int = 40
  carry_steps: int = 90
  lower_steps: int = 40
  # Heights: object bottom this far above the tallest obstacle near the carry path and the place
  # support; a placed object is let go this far above its resting height. Pressing it onto the
  # support instead makes the pinched rim pivot and can squirt the bowl out of the fingers.
  carry_clearance: float = 0.04
  place_hover: float = 0.004
  # Palm this far above an `In` region's top when releasing into it (a basket's walls).
  container_palm_clearance: float = 0.015
  # Obstacles within this distance of the straight carry path count for the carry height.
  path_margin: float = 0.08
  # Targets are kept within this shoulder (joint 2) to flange distance [m] (`ScriptedExpert.
  # _within_reach`): the farthest legitimate grasps, the bowls in the open drawer and on the
  # cabinet, need up to ~0.78 over their 50 initial states; the Panda tops out near 0.85.
  max_reach: float = 0.80
  # A place on a level region site (`On`, e.g. the cabinet top) whose flange would be farther than
  # this from the shoulder moves towards the shoulder by the excess, up to the site's smaller
  # half-size less the object's radius and `place_edge_margin`. LIBERO-Goal task 2 (the wine
  # bottle on the cabinet top) lowered at 0.76-0.79 m in every state, where the arm met its
  # limits: the wrist correction grew until the physics went non-finite (1 of 24 states on the
  # CPU, 15 of 50 on an H200).
  place_reach_comfort: float = 0.72
  place_edge_margin: float = 0.01
  # Randomisation (uniform ranges; `randomize=False` uses the midpoints and no drift).
  randomize: bool = True
  pregrasp_height: tuple[float, float] = (0.07, 0.11)
  grasp_dz: tuple[float, float] = (-0.003, 0.003)
  speed: tuple[float, float] = (0.85, 1.0)
  extra_clearance: tuple[float, float] = (0.0, 0.03)
  place_jitter_on: float = 0.006  # radius of the place offset for `On` (LIBERO's bound: 0.03)
  place_jitter_in: float = 0.012  # ... and for `In` (a basket region is +-0.061)
  close_steps: tuple[int, int] = (2, 5)  # [lo, hi): steps squeezing after the pads touch
  release_steps: tuple[int, int] = (5, 8)
  drift_std: float = 0.04  # stationary std of the OU drift on free-space moves (action units)
  drift_decay: float = 0.85  # OU decay per step
