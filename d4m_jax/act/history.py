"""Which frames of the episode so far the action model sees.

The paper conditions on "8 frames uniformly sampled from the history" plus the current
observation. At step t the history is steps [0, t); its n samples are t_i = floor(i t / n),
i = 0 .. n - 1 (the keyframe rule of ``d4m_jax.data.keyframes`` applied to the history), so the
oldest step 0 is always included and at t = 0 every sample is the current frame. Training
(``dataset``) and the closed-loop policy (``policy``) both call this, so the model sees the same
spacing in both.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def history_indices(t, num_history: int, xp=np):
  """Steps of the S = num_history + 1 frames seen at step t, oldest first, t last.

  Args:
    t: the current step (>= 0): a Python/NumPy int, or a traced int array of any shape [...]
      with ``xp=jnp``.
    num_history: n past frames.
    xp: ``np`` (host data pipeline) or ``jnp`` (inside a jitted policy).

  Returns:
    [..., n + 1] integer steps, non-decreasing, each in [0, t].
  """
  t = xp.asarray(t)
  i = xp.arange(num_history, dtype=t.dtype if t.dtype.kind == "i" else np.int64)
  past = (i * t[..., None]) // max(num_history, 1)
  return xp.concatenate([past, t[..., None]], axis=-1)


def history_indices_jnp(t, num_history: int):
  """``history_indices`` under jit (``t`` an int32 array [...])."""
  return history_indices(t, num_history, xp=jnp)
