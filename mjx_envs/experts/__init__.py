"""Privileged-state scripted experts for the LIBERO-style suites (issue section 3).

  from mjx_envs import experts
  env = mjx_envs.load("libero_spatial/<task>", render_cameras=())
  expert = experts.make_expert(env)
  carry = expert.init(obs_batch, key)
  carry, action, extras = expert.step(carry, obs_batch, key)   # action [B, 7] in [-1, 1]

The expert follows `mjx_envs.rollout.Policy` (`init(obs, key)`, `expert(carry, obs, key)`), so
`mjx_envs.rollout.make_rollout` / `mjx_envs.evaluation` run it like any learned policy.

Modules:
  grasps.py    grasp candidates per object shape (bowl rim, box axis) and their clearance scores
  scripted.py  the finite-state machine (approach, descend, grasp, lift, carry, lower, release,
               retreat), `make_expert`, `ExpertConfig`
"""

from mjx_envs.experts.grasps import GraspSet, grasp_set
from mjx_envs.experts.scripted import (
  PHASES,
  ExpertCarry,
  ExpertConfig,
  ScriptedExpert,
  TaskSpec,
  make_expert,
  task_spec,
)

__all__ = [
  "ExpertCarry",
  "ExpertConfig",
  "GraspSet",
  "PHASES",
  "ScriptedExpert",
  "TaskSpec",
  "grasp_set",
  "make_expert",
  "task_spec",
]
