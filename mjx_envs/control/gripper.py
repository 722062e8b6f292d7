"""robosuite's PandaGripper action: a per-substep accumulator into the finger servo targets.

`shared/specs/libero.md` section 5.1: each 2 ms substep the accumulator c in [-1, 1]^2 moves by
`[-1, +1] * speed * sign(a)` (speed 0.01), and the servo targets are the actuator ranges' midpoints
plus half-widths times c: finger1 = 0.02 (1 + c0), finger2 = 0.02 (c1 - 1). So a = +1 closes,
-1 opens, 0 holds, and a full swing takes 200 substeps = 8 control steps. c starts at 0 (half
open) on reset.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

SPEED = 0.01
_DIRECTION = (-1.0, 1.0)
# Finger actuator ranges [0, 0.04] and [-0.04, 0]: midpoints and half-widths.
_MID = (0.02, -0.02)
_HALF = (0.02, 0.02)


def accumulate(accum: jax.Array, command: jax.Array, speed: float = SPEED) -> jax.Array:
  """One substep of the accumulator.

  Args:
    accum: [2] current accumulator in [-1, 1].
    command: [] gripper action a[6]; only its sign matters.
    speed: accumulator change per substep.

  Returns:
    [2] the updated accumulator.
  """
  step = jnp.asarray(_DIRECTION, accum.dtype) * speed * jnp.sign(command)
  return jnp.clip(accum + step, -1.0, 1.0)


def finger_targets(accum: jax.Array) -> jax.Array:
  """[2] accumulator -> [2] finger servo targets [m] (robot0_gripper_finger1/2 ctrl)."""
  return jnp.asarray(_MID, accum.dtype) + jnp.asarray(_HALF, accum.dtype) * accum
