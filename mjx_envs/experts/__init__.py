"""Privileged-state scripted experts for the LIBERO-style suites (issue section 3).

  from mjx_envs import experts
  env = mjx_envs.load("libero_spatial/<task>", render_cameras=())
  expert = experts.make_expert(env)
  carry = expert.init(obs_batch, key)
  carry, action, extras = expert.step(carry, obs_batch, key)   # action [B, 7] in [-1, 1]

The expert follows `mjx_envs.rollout.Policy` (`init(obs, key)`, `expert(carry, obs, key)`), so
`mjx_envs.rollout.make_rollout` / `mjx_envs.evaluation` run it like any learned policy.

Modules:
  config.py    the phases (approach, descend, grasp, lift, carry, lower, release, retreat) and
               `ExpertConfig` (gains, thresholds, randomisation ranges)
  spec.py      `TaskSpec` / `task_spec(env)`: the goal, shapes and obstacles read from an env
  grasps.py    grasp candidates per object shape (bowl rim, box axis)
  obstacles.py the other objects and fixture parts as rounded boxes; grasp clearance scores
  poses.py     quaternion arithmetic: grasp orientations, rotation errors, norm caps
  scripted.py  the batched pick-and-place finite-state machine `ScriptedExpert`
  skills.py    `MoveSkill`: a batched move sequence with a goal check (the multi-stage skills)
  articulated.py  drawer open / close and knob turn skills on fixture joints
  push.py      pushing an object too wide to grasp (a plate) into a table region
  door.py      swinging a fixture's hinged door shut (the microwave)
  transit.py   up and over what the previous stage left the hand next to
  reorient.py  turning a held object onto a narrow slot's axis (the book into the caddy)
  shared_region.py  two objects placed on the two sides of one region (the basket, the stove)
  place_grasp.py    a grasp chosen for the place too, into what a drawer or door shuts
  sequence.py  `SequenceExpert`: skills one after the other, per world
  planner.py   `plan_stages(problem, scene)` and `make_expert(env)` for any task
"""

from mjx_envs.experts.config import PHASES, ExpertConfig
from mjx_envs.experts.grasps import GraspSet, grasp_set
from mjx_envs.experts.planner import Stage, make_expert, plan_stages
from mjx_envs.experts.scripted import SAFE_ACTION, ExpertCarry, ScriptedExpert
from mjx_envs.experts.sequence import SequenceExpert
from mjx_envs.experts.skills import Move, MoveSkill
from mjx_envs.experts.spec import TaskSpec, task_spec

__all__ = [
  "ExpertCarry",
  "ExpertConfig",
  "GraspSet",
  "Move",
  "MoveSkill",
  "PHASES",
  "SAFE_ACTION",
  "ScriptedExpert",
  "SequenceExpert",
  "Stage",
  "TaskSpec",
  "grasp_set",
  "make_expert",
  "plan_stages",
  "task_spec",
]
