"""`SequenceExpert`: runs a static tuple of skills one after the other, per world.

  expert = SequenceExpert((drawer_skill(...), ScriptedExpert(spec)), record_obj="plate_1")
  carry = expert.init(obs, key)
  carry, action, extras = expert.step(carry, obs, key)   # extras["stage"] [B] int32

A skill is anything with `init_single(obs, key) -> carry` and `step_single(carry, obs, key) ->
(carry, action [7], extras)` whose extras hold `"done"` (bool[]): `skills.MoveSkill`,
`scripted.ScriptedExpert`. The carry holds the stage index and every skill's carry. Each step runs
the active skill; when it reports done, the next skill's carry is re-initialised from the current
observation (its grasp choice and waypoints see the scene as the previous stage left it) and it
takes over on the following step. The last skill keeps running after it is done.

Every skill is evaluated every step and the active one's outputs are selected. Under `vmap` (the
batched API) a `lax.switch` on a per-world index lowers to the same select over all branches, so
this costs nothing extra and keeps one code path; the skills are small next to the physics step.

A world whose observation is not finite gets `scripted.SAFE_ACTION` and keeps its carry.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from flax import struct
import jax
import jax.numpy as jnp

from mjx_envs.experts.scripted import guard_non_finite
from mjx_envs.experts.skills import Batched


@struct.dataclass
class SequenceCarry:
  stage: jax.Array  # [] int32 index of the active skill
  carries: tuple  # one carry per skill


@dataclasses.dataclass(frozen=True)
class SequenceSpec:
  """What diagnostics read from an expert (`experiments.expert_sweep` records
  `privileged/<obj>_pos`): the object the task moves, or `goal_object` (the goal's first
  argument: the drawer, the stove) when it moves none."""

  obj: str
  stages: tuple[str, ...]


class SequenceExpert(Batched):
  """Skills in order (see the module docstring).

  Args:
    skills: the stages' skills, at least one.
    record_obj: `SequenceSpec.obj`.
    names: stage names for diagnostics (default: each skill's `name`, else its class name).
  """

  def __init__(self, skills: tuple[Any, ...], record_obj: str = "goal_object",
               names: tuple[str, ...] | None = None):
    if not skills:
      raise ValueError("SequenceExpert needs at least one skill")
    self.skills = tuple(skills)
    names = names or tuple(getattr(s, "name", type(s).__name__) for s in self.skills)
    self.spec = SequenceSpec(record_obj, tuple(names))

  def init_single(self, obs: dict[str, jax.Array], key: jax.Array | None = None) -> SequenceCarry:
    keys = jax.random.split(key if key is not None else jax.random.PRNGKey(0), len(self.skills))
    carries = tuple(s.init_single(obs, k if key is not None else None)
                    for s, k in zip(self.skills, keys))
    return SequenceCarry(stage=jnp.zeros((), jnp.int32), carries=carries)

  def step_single(self, carry: SequenceCarry, obs: dict[str, jax.Array], key: jax.Array):
    """One control step of one world: `(carry, action [7], extras)`."""
    n = len(self.skills)
    k_step, k_init = jax.random.split(key)
    outs = [s.step_single(c, obs, k) for s, c, k in
            zip(self.skills, carry.carries, jax.random.split(k_step, n))]
    stage = carry.stage
    action = jnp.stack([o[1] for o in outs])[stage]
    dones = jnp.stack([jnp.asarray(o[2]["done"], bool) for o in outs])
    phases = jnp.stack([jnp.asarray(o[2].get("phase", 0), jnp.int32) for o in outs])
    advance = dones[stage] & (stage < n - 1)
    nxt = jnp.where(advance, stage + 1, stage).astype(jnp.int32)
    carries = []
    for i, (s, (new, _, _), k) in enumerate(zip(self.skills, outs, jax.random.split(k_init, n))):
      kept = jax.tree.map(lambda a, b, i=i: jnp.where(stage == i, a, b), new, carry.carries[i])
      fresh = s.init_single(obs, k)
      carries.append(jax.tree.map(lambda a, b, i=i: jnp.where(advance & (nxt == i), a, b),
                                  fresh, kept))
    new_carry = SequenceCarry(stage=nxt, carries=tuple(carries))
    new_carry, action, finite = guard_non_finite(obs, carry, new_carry, action)
    extras = {"stage": stage, "phase": phases[stage], "done": dones[n - 1] & (stage == n - 1),
              "finite": finite}
    return new_carry, action, extras
