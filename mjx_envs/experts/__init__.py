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
  scripted.py  the batched finite-state machine `ScriptedExpert` and `make_expert`
"""

from mjx_envs.experts.config import PHASES, ExpertConfig
from mjx_envs.experts.grasps import GraspSet, grasp_set
from mjx_envs.experts.scripted import SAFE_ACTION, ExpertCarry, ScriptedExpert, make_expert
from mjx_envs.experts.spec import TaskSpec, task_spec

__all__ = [
  "ExpertCarry",
  "ExpertConfig",
  "GraspSet",
  "PHASES",
  "SAFE_ACTION",
  "ScriptedExpert",
  "TaskSpec",
  "grasp_set",
  "make_expert",
  "task_spec",
]
