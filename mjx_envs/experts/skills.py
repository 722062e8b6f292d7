"""`MoveSkill`: a batched finite-state machine that drives the grip site through a list of moves.

  skill = MoveSkill("open_drawer", moves, success=is_open, aux=handle_pos)
  carry = skill.init(obs, key)
  carry, action, extras = skill.step(carry, obs, key)   # action [B, 7]; extras["done"] [B] bool

A skill is a static tuple of `Move`s. Each move names a grip-site pose (position [3], xyzw
quaternion [4]) computed every step from the observation and the carry, the gripper command, and
when it ends: the pose is reached within `pos_tol` / `rot_tol` after at least `min_steps`, its
`until(obs, carry)` condition holds (e.g. "the drawer is open"), or `max_steps` pass. Targets may
use the pose the hand had when the move started (`carry.entry_pos`, `carry.entry_quat`) and the
skill's `aux(obs)` vector at that moment (`carry.entry_aux`, e.g. the drawer handle's position),
which is how "pull 15 cm from where the handle was grasped" or "turn the wrist 0.9 rad from the
grasp" are written; `carry.memo` holds per-episode values that `prepare(obs, key)` chose at
`init` (a push's waypoints, which of two equivalent hand orientations to use). `hold_entry` (stay
put while the fingers close or open) and `rise_from_entry(h)` are the targets most skills share.

After the last move the skill checks `success(obs)` (its own goal predicate, read from privileged
observations): done if it holds, else it starts over from the first move (a slipped pinch, a
plate pushed off line). A skill whose goal already holds at `init` is done at once.

Motion is the scripted pick-and-place expert's law (`mjx_envs.experts.scripted`): a saturated
proportional step on the OSC_POSE deltas with gain `ExpertConfig.precise_gain` within
`slow_zone` of the target, capped per move and rate-limited per step, so moves are smooth straight
lines. Each episode draws a speed factor from `ExpertConfig.speed`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

from flax import struct
import jax
import jax.numpy as jnp

from mjx_envs.experts import poses
from mjx_envs.experts.config import OPEN, ExpertConfig

Obs = dict[str, jax.Array]


@struct.dataclass
class SkillCarry:
  """Per-world state of a `MoveSkill` (leading [B] axis in the batched API)."""

  move: jax.Array  # [] int32 index of the current move
  t_move: jax.Array  # [] int32 steps spent in it
  t: jax.Array  # [] int32 steps since init
  done: jax.Array  # [] bool: the skill's goal holds and its last move has ended
  retries: jax.Array  # [] int32 times the moves started over
  prev_action: jax.Array  # [6] last arm action (rate limiting)
  integral: jax.Array  # [3] integrated position error near the target [m]
  entry_pos: jax.Array  # [3] grip-site position when the move started
  entry_quat: jax.Array  # [4] xyzw hand orientation then
  entry_aux: jax.Array  # [A] `aux(obs)` then
  memo: jax.Array  # [K] per-episode values from `prepare`
  speed: jax.Array  # [] episode speed factor


@dataclasses.dataclass(frozen=True)
class Move:
  """One move of a skill.

  Attributes:
    name: for diagnostics (`MoveSkill.move_names`).
    target: `fn(obs, carry) -> (pos [3], quat [4] xyzw)`, the grip-site goal of one world.
    grip: gripper command while moving (-1 open, +1 close).
    pos_tol, rot_tol: the pose counts as reached within these [m], [rad].
    min_steps: the move lasts at least this long (closing fingers, letting go).
    max_steps: ... and at most this long (a target blocked by a contact).
    speed: action-norm cap of the position part (times the episode speed factor).
    until: optional `fn(obs, carry) -> bool[]` that ends the move early (the carry gives
      conditions on its per-episode `memo`: a dragged plate reaching the corner of its path).
    precise: near the target use `precise_gain` and the integral (off for pushes: against a
      contact they would only press harder).
  """

  name: str
  target: Callable[[Obs, SkillCarry], tuple[jax.Array, jax.Array]]
  grip: float = OPEN
  pos_tol: float = 0.01
  rot_tol: float = 0.1
  min_steps: int = 0
  max_steps: int = 80
  speed: float = 1.0
  until: Callable[[Obs, SkillCarry], jax.Array] | None = None
  precise: bool = True


def hold_entry(obs: Obs, carry: SkillCarry):
  """Move target: the pose the hand had when the move started (closing or opening the fingers)."""
  del obs
  return carry.entry_pos, carry.entry_quat


def rise_from_entry(height: float) -> Callable[[Obs, SkillCarry], tuple[jax.Array, jax.Array]]:
  """Move target: `height` [m] straight above the pose the hand had when the move started."""
  def target(obs: Obs, carry: SkillCarry):
    del obs
    return carry.entry_pos + jnp.array([0.0, 0.0, height], jnp.float32), carry.entry_quat
  return target


def _zero_memo(obs: Obs, key: jax.Array) -> jax.Array:
  del obs, key
  return jnp.zeros((1,), jnp.float32)


class Batched:
  """The batched API over `init_single` / `step_single` of one world (vmapped over [B])."""

  def init(self, obs: Obs, key: jax.Array | None = None) -> Any:
    """Batched `init_single`: obs leaves carry a leading [B] axis; `key` is one PRNG key."""
    if key is None:
      return jax.vmap(self.init_single)(obs)
    batch = jax.tree.leaves(obs)[0].shape[0]
    return jax.vmap(self.init_single)(obs, jax.random.split(key, batch))

  def step(self, carry: Any, obs: Obs, key: jax.Array):
    """Batched step: `(carry, action [B, 7], extras {name: [B]})`; `key` is one PRNG key."""
    batch = jax.tree.leaves(obs)[0].shape[0]
    return jax.vmap(self.step_single)(carry, obs, jax.random.split(key, batch))

  def __call__(self, carry: Any, obs: Obs, key: jax.Array):
    """`mjx_envs.rollout.Policy` protocol: `(carry, action [B, 7])`."""
    carry, action, _ = self.step(carry, obs, key)
    return carry, action


class MoveSkill(Batched):
  """A batched move sequence with a goal check (see the module docstring).

  Args:
    name: the skill's name (planner stage kind).
    moves: the moves, in order.
    success: `fn(obs) -> bool[]`: the skill's goal holds in one world.
    aux: `fn(obs) -> [A]`: the vector recorded at each move's start (default: none).
    prepare: `fn(obs, key) -> [K]`: per-episode values chosen at `init` (default: none).
    config: `ExpertConfig` (OSC scale, gains, rate limits, speed range).
  """

  def __init__(self, name: str, moves: tuple[Move, ...], success: Callable[[Obs], jax.Array],
               aux: Callable[[Obs], jax.Array] | None = None,
               prepare: Callable[[Obs, jax.Array], jax.Array] | None = None,
               config: ExpertConfig = ExpertConfig()):
    if not moves:
      raise ValueError(f"skill {name!r} has no moves")
    self.name, self.moves, self.success, self.config = name, tuple(moves), success, config
    self.aux = aux or (lambda obs: jnp.zeros((1,), jnp.float32))
    self.prepare = prepare or _zero_memo

  @property
  def move_names(self) -> tuple[str, ...]:
    return tuple(m.name for m in self.moves)

  # ---- one world -------------------------------------------------------------------------------

  def init_single(self, obs: Obs, key: jax.Array | None = None) -> SkillCarry:
    """The carry of one world when the skill starts (done at once if its goal already holds)."""
    c = self.config
    k_speed, k_prep = jax.random.split(key if key is not None else jax.random.PRNGKey(0))
    lo, hi = c.speed
    if c.randomize and key is not None:
      speed = jax.random.uniform(k_speed, (), jnp.float32, lo, hi)
    else:
      speed = jnp.asarray(0.5 * (lo + hi), jnp.float32)
    zi = jnp.zeros((), jnp.int32)
    return SkillCarry(
      move=zi, t_move=zi, t=zi, done=jnp.asarray(self.success(obs), bool), retries=zi,
      prev_action=jnp.zeros(6, jnp.float32), integral=jnp.zeros(3, jnp.float32),
      entry_pos=obs["eef_pos"].astype(jnp.float32),
      entry_quat=obs["eef_quat"].astype(jnp.float32),
      entry_aux=jnp.asarray(self.aux(obs), jnp.float32),
      memo=jnp.asarray(self.prepare(obs, k_prep), jnp.float32), speed=speed)

  def _targets(self, obs: Obs, carry: SkillCarry):
    pos, quat = zip(*(m.target(obs, carry) for m in self.moves))
    return jnp.stack(pos), jnp.stack(quat)

  def step_single(self, carry: SkillCarry, obs: Obs, key: jax.Array):
    """One control step of one world: `(carry, action [7], extras)`; extras["done"] bool[]."""
    del key
    c, moves = self.config, self.moves
    n = len(moves)
    eef, eef_quat = obs["eef_pos"], obs["eef_quat"]
    pick = lambda values, dtype=jnp.float32: jnp.asarray(values, dtype)[carry.move]
    pos_t, quat_t = self._targets(obs, carry)
    err = pos_t[carry.move] - eef
    rot_err = poses.rotation_error(quat_t[carry.move], eef_quat)
    reached = ((jnp.linalg.norm(err) < pick([m.pos_tol for m in moves]))
               & (jnp.linalg.norm(rot_err) < pick([m.rot_tol for m in moves]))
               & (carry.t_move >= pick([m.min_steps for m in moves], jnp.int32)))
    untils = [m.until(obs, carry) if m.until is not None else jnp.zeros((), bool)
              for m in moves]
    ended = (reached | jnp.stack(untils)[carry.move]
             | (carry.t_move >= pick([m.max_steps for m in moves], jnp.int32)))
    ended = ended & ~carry.done
    last = carry.move == n - 1
    success = jnp.asarray(self.success(obs), bool)
    done = carry.done | (ended & last & success)
    retry = ended & last & ~success
    move = jnp.where(ended & ~last, carry.move + 1, carry.move)
    move = jnp.where(retry, 0, move).astype(jnp.int32)
    entered = ended & ~done
    carry = carry.replace(
      move=move, t_move=jnp.where(entered, 0, carry.t_move + 1).astype(jnp.int32),
      t=carry.t + 1, done=done, retries=carry.retries + retry.astype(jnp.int32),
      entry_pos=jnp.where(entered, eef, carry.entry_pos),
      entry_quat=jnp.where(entered, eef_quat, carry.entry_quat),
      entry_aux=jnp.where(entered, jnp.asarray(self.aux(obs), jnp.float32), carry.entry_aux))

    # Targets of the (new) move, from the updated entry pose.
    pos_t, quat_t = self._targets(obs, carry)
    err = pos_t[move] - eef
    # Near the target: the precise gain plus a slow integral, which removes the OSC's sag of up
    # to ~1.5 cm at full reach (reset per move, only below `integral_zone` per axis).
    close = (jnp.linalg.norm(err) < c.slow_zone) & jnp.asarray([m.precise for m in moves])[move]
    gain = jnp.where(close, c.precise_gain, c.pos_gain)
    integral = jnp.where(entered, 0.0, carry.integral)
    integral = jnp.where(close & (jnp.abs(err) < c.integral_zone), integral + c.integral_gain * err,
                         integral)
    integral = jnp.clip(integral, -c.integral_limit, c.integral_limit)
    cap = jnp.asarray([m.speed for m in moves], jnp.float32)[move] * carry.speed
    a_pos = poses.cap_norm(gain * (err + integral) / c.max_dpos, cap)
    rot_err = poses.rotation_error(quat_t[move], eef_quat)
    a_rot = poses.cap_norm(c.rot_gain * rot_err / c.max_drot, c.max_rot_speed)
    a_arm = jnp.concatenate([a_pos, a_rot])
    a_arm = jnp.where(done, 0.0, a_arm)  # finished: hold still until the next stage starts
    delta = c.max_action_delta
    a_arm = carry.prev_action + jnp.clip(a_arm - carry.prev_action, -delta, delta)
    a_arm = jnp.clip(a_arm, -1.0, 1.0)
    grip = jnp.asarray([m.grip for m in moves], jnp.float32)[move]
    grip = jnp.where(done, OPEN, grip)
    action = jnp.concatenate([a_arm, grip[None]]).astype(jnp.float32)
    carry = carry.replace(prev_action=a_arm, integral=integral)
    extras = {"phase": carry.move, "done": carry.done, "retries": carry.retries}
    return carry, action, extras
