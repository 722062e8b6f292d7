"""Z-scoring of proprio and actions with dataset statistics (ACT's normalisation).

ACT z-scores qpos and actions with the training set's mean and standard deviation, the standard
deviation clipped below at 1e-2 so a constant dimension (e.g. an unused rotation axis of a
scripted expert) is not blown up. The statistics travel with the trained model
(``to_json`` / ``from_json``): the closed-loop policy normalises its proprio and un-normalises the
predicted chunk with exactly the numbers the model was trained on.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Iterable

import numpy as np

STD_FLOOR = 1e-2


@dataclasses.dataclass(frozen=True)
class Normalizer:
  """Per-dimension statistics.

  Attributes:
    proprio_mean, proprio_std: [P] float32.
    action_mean, action_std: [A] float32 (std already floored at ``STD_FLOOR``).
  """

  proprio_mean: np.ndarray
  proprio_std: np.ndarray
  action_mean: np.ndarray
  action_std: np.ndarray

  def __post_init__(self):
    for a, b in (("proprio_mean", "proprio_std"), ("action_mean", "action_std")):
      m, s = np.asarray(getattr(self, a)), np.asarray(getattr(self, b))
      if m.ndim != 1 or m.shape != s.shape:
        raise ValueError(f"Normalizer: {a} {m.shape} and {b} {s.shape} must be equal 1-D shapes")
      if not (np.all(np.isfinite(m)) and np.all(np.isfinite(s)) and np.all(s > 0)):
        raise ValueError(f"Normalizer: {a}/{b} must be finite with {b} > 0")

  @property
  def proprio_dim(self) -> int:
    return int(np.asarray(self.proprio_mean).shape[0])

  @property
  def action_dim(self) -> int:
    return int(np.asarray(self.action_mean).shape[0])

  # Work on NumPy and jax arrays alike (array ops only, constants cast to the input's dtype).
  def normalize_proprio(self, x):
    """[..., P] raw -> z-scored."""
    return (x - np.asarray(self.proprio_mean, np.float32)) / np.asarray(self.proprio_std, np.float32)

  def normalize_actions(self, a):
    """[..., A] raw -> z-scored."""
    return (a - np.asarray(self.action_mean, np.float32)) / np.asarray(self.action_std, np.float32)

  def unnormalize_actions(self, a):
    """[..., A] z-scored -> raw."""
    return a * np.asarray(self.action_std, np.float32) + np.asarray(self.action_mean, np.float32)

  def to_json(self) -> dict[str, list[float]]:
    return {k: np.asarray(getattr(self, k), np.float64).tolist()
            for k in ("proprio_mean", "proprio_std", "action_mean", "action_std")}

  @classmethod
  def from_json(cls, obj: dict[str, Any], source: str = "normalizer") -> "Normalizer":
    """Inverse of ``to_json``.

    Raises:
      ValueError: a missing key (named with ``source``).
    """
    keys = ("proprio_mean", "proprio_std", "action_mean", "action_std")
    missing = [k for k in keys if k not in obj]
    if missing:
      raise ValueError(f"{source}: normalizer statistics lack {missing}")
    return cls(**{k: np.asarray(obj[k], np.float32) for k in keys})


def _moments(chunks: Iterable[np.ndarray], name: str) -> tuple[np.ndarray, np.ndarray]:
  """Mean and (floored) std over the rows of several [T_i, D] arrays, in float64."""
  n, total, total_sq, dim = 0, None, None, None
  for x in chunks:
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or (dim is not None and x.shape[1] != dim):
      raise ValueError(f"Normalizer.fit: {name} arrays must be [T, {dim or 'D'}], got {x.shape}")
    dim = x.shape[1]
    total = x.sum(0) if total is None else total + x.sum(0)
    total_sq = np.square(x).sum(0) if total_sq is None else total_sq + np.square(x).sum(0)
    n += x.shape[0]
  if not n:
    raise ValueError(f"Normalizer.fit: no {name} rows")
  mean = total / n
  std = np.sqrt(np.maximum(total_sq / n - np.square(mean), 0.0))
  return mean.astype(np.float32), np.maximum(std, STD_FLOOR).astype(np.float32)


def fit(proprio: Iterable[np.ndarray], actions: Iterable[np.ndarray]) -> Normalizer:
  """Statistics over every step of every episode.

  Args:
    proprio: per-episode [T_i, P] arrays.
    actions: per-episode [T_i, A] arrays.
  """
  pm, ps = _moments(proprio, "proprio")
  am, as_ = _moments(actions, "actions")
  return Normalizer(pm, ps, am, as_)
