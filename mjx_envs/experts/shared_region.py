"""Two places into one region: the objects go side by side instead of onto each other.

  spread = spread_for(scene, (obj_a, obj_b), region_half)
  first = OffsetPlace(skill_a, target_key, obj_b, spread, -1.0)   # to the far side from obj_b
  second = OffsetPlace(skill_b, target_key, obj_b, spread, +1.0)  # to the near side

LIBERO-10 puts two objects into one region in four tasks (both groceries in the basket, both moka
pots on the stove). The pick-and-place expert aims at the region's centre, so the second object
landed on the first (measured: 0/4 on "put both moka pots on the stove", the second pot stacked on
the first, or knocking it off). `OffsetPlace` wraps a place skill and shows it the region's centre
moved by an offset chosen when the skill starts: along the line from the region's centre towards
the second object's position at that moment, the first object goes `spread` to the far side and
the second `spread` to the near side, so the second carry never passes over the first object.

`spread` = min(smaller region half-size - `EDGE_MARGIN`, mean of the two objects' radii + `GAP`):
the objects' origins stay inside the region (LIBERO's `On`/`In` test the origin) and their bodies
apart where the region is large enough.
"""

from __future__ import annotations

from typing import Any

from flax import struct
import jax
import jax.numpy as jnp

from mjx_envs.experts.skills import Batched

# Offset origins stay this far inside the region's half-size [m]: more than the expert's place
# jitter (`ExpertConfig.place_jitter_in`, 1.2 cm).
EDGE_MARGIN = 0.02
# ... and the objects' bounding radii this far apart, where the region allows [m]. (1.5 cm instead
# gave the same 3/4 on task 8's first four states: its failure is not the pots' spacing.)
GAP = 0.005


@struct.dataclass
class OffsetCarry:
  inner: Any  # the wrapped skill's carry
  offset: jax.Array  # [3] world offset of the place target


class OffsetPlace(Batched):
  """A place skill aiming at `privileged/<target_key>_pos` + an offset fixed at `init_single`.

  Args:
    skill: the wrapped skill (`scripted.ScriptedExpert`), reading its place target from
      `privileged/<target_key>_pos`.
    target_key: that observation key's stem (`TaskSpec.target_key`).
    other: the object whose position at the skill's start sets the offset's direction (the
      second of the two objects).
    spread: offset length [m]; `sign` +1 places towards `other`, -1 away from it.
  """

  def __init__(self, skill: Any, target_key: str, other: str, spread: float, sign: float):
    self.skill, self.key, self.other = skill, target_key, other
    self.spread, self.sign = float(spread), float(sign)
    self.name = getattr(skill, "name", type(skill).__name__)
    self.spec = getattr(skill, "spec", None)

  def _offset(self, obs) -> jax.Array:
    centre = obs[f"privileged/{self.key}_pos"]
    d = (obs[f"privileged/{self.other}_pos"] - centre)[:2]
    n = jnp.linalg.norm(d)
    # An object already at the centre gives no direction: use +y (either side would do).
    u = jnp.where(n > 1e-6, d / jnp.maximum(n, 1e-6), jnp.array([0.0, 1.0]))
    return jnp.concatenate([self.sign * self.spread * u, jnp.zeros(1)]).astype(jnp.float32)

  def _shifted(self, obs, offset):
    key = f"privileged/{self.key}_pos"
    return {**obs, key: obs[key] + offset}

  def init_single(self, obs, key=None) -> OffsetCarry:
    offset = self._offset(obs)
    return OffsetCarry(self.skill.init_single(self._shifted(obs, offset), key), offset)

  def step_single(self, carry: OffsetCarry, obs, key):
    inner, action, extras = self.skill.step_single(carry.inner, self._shifted(obs, carry.offset),
                                                   key)
    return carry.replace(inner=inner), action, extras


def spread_for(scene, objects: tuple[str, str], region_half: jax.Array | Any) -> float:
  """The offset length for two objects sharing a region of horizontal half-sizes `region_half`."""
  radii = [scene.object_models[o].radius for o in objects]
  return float(min(min(region_half[0], region_half[1]) - EDGE_MARGIN,
                   0.5 * sum(radii) + GAP))
