"""Length-agnostic imagination (the paper's "Dream"): compress an episode to n keyframes.

S(tau) = {x_{t_i}}, t_i = floor(i / n * T), for an episode of any length T and a fixed n (93 in
the paper, which is 1 + 4 * 23: a 93-frame clip tokenizes to 24 latent frames). Indices are
0-based here, i = 0 .. n - 1, so the first keyframe is the episode's first frame (what
image-to-video generation conditions on) and the spacing is T / n steps. The paper writes
i = 1 .. n; taken literally with 0-based frames that would index frame T, past the end.

For T < n the indices repeat: each frame appears floor(n / T) or ceil(n / T) times, in order, so
a short episode plays in slow motion and still fills n frames (the sequence is non-decreasing and
covers every step). ``endpoint=True`` instead spreads the keyframes over [0, T - 1] so the
last frame (the success frame) is always included.

Every keyframe keeps its source step, so actions and states stay aligned with the frames.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

import numpy as np

from d4m_jax.data import episodes as episodes_lib

DEFAULT_NUM_KEYFRAMES = 93


def keyframe_indices(num_steps: int, n: int = DEFAULT_NUM_KEYFRAMES,
                     endpoint: bool = False) -> np.ndarray:
  """Source steps of the n keyframes of a T-step episode.

  Args:
    num_steps: T >= 1.
    n: keyframes, >= 1.
    endpoint: False (the paper): t_i = floor(i T / n), i = 0 .. n - 1. True:
      t_i = floor(i (T - 1) / (n - 1)), so t_0 = 0 and t_{n-1} = T - 1.

  Returns:
    [n] int64, non-decreasing, in [0, T).

  Raises:
    ValueError: T or n < 1.
  """
  if num_steps < 1 or n < 1:
    raise ValueError(f"keyframe_indices: need T >= 1 and n >= 1, got T={num_steps}, n={n}")
  i = np.arange(n, dtype=np.int64)
  if endpoint:
    if n == 1:
      return np.zeros(1, np.int64)
    return (i * (num_steps - 1)) // (n - 1)  # exact integer floor, no float rounding
  return (i * num_steps) // n


@dataclasses.dataclass(frozen=True)
class KeyframeClip:
  """An episode compressed to n keyframes.

  Attributes:
    frames: camera -> [n, H, W, 3] uint8 (upright).
    source_steps: [n] int64, the episode step of each keyframe.
    actions: [n, A] the action taken at each keyframe's step.
    states: [n, S] the state at each keyframe's step, or None.
    proprio: name -> [n, ...].
    num_steps: T of the source episode.
    language: the instruction.
    task: the task name.
    source: (file, demo key) of the episode.
  """

  frames: Mapping[str, np.ndarray]
  source_steps: np.ndarray
  actions: np.ndarray
  states: np.ndarray | None
  proprio: Mapping[str, np.ndarray]
  num_steps: int
  language: str
  task: str
  source: tuple[str, str]


def compress(episode: episodes_lib.Episode, n: int = DEFAULT_NUM_KEYFRAMES,
             endpoint: bool = False) -> KeyframeClip:
  """S(tau) of a loaded ``Episode``: every per-step array taken at ``keyframe_indices``."""
  idx = keyframe_indices(episode.num_steps, n, endpoint)
  return KeyframeClip(
    frames={k: v[idx] for k, v in episode.frames.items()},
    source_steps=idx,
    actions=episode.actions[idx],
    states=None if episode.states is None else episode.states[idx],
    proprio={k: v[idx] for k, v in episode.proprio.items()},
    num_steps=episode.num_steps,
    language=episode.language,
    task=episode.task,
    source=episode.source,
  )
