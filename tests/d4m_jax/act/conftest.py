"""Shared fixtures of the action-model data tests: episode files whose content encodes the step.

Frame t of demo k is constant: every agentview pixel is (t, k, 7) and every eye_in_hand pixel
(t, k, 200), so any resize keeps it and a test reads the step back from pixel [0, 0, 0].
Proprio and actions also carry t and k, so a sample can be traced to its (demo, step).
"""

import math

import jax
import numpy as np
import pytest

from d4m_jax.data import episode_writer
from d4m_jax.data import episodes as episodes_lib

CAMERA_TAG = {"agentview_rgb": 7, "eye_in_hand_rgb": 200}


def make_episode(k: int, num_steps: int, size: int, drop: tuple[str, ...] = ()):
  """Demo k with ``num_steps`` steps of [size, size] frames (see the module docstring)."""
  t = np.arange(num_steps, dtype=np.float64)
  frames = {}
  for cam, tag in CAMERA_TAG.items():
    px = np.stack([np.arange(num_steps) % 256, np.full(num_steps, k),
                   np.full(num_steps, tag)], -1).astype(np.uint8)
    frames[cam] = np.ascontiguousarray(
      np.broadcast_to(px[:, None, None, :], (num_steps, size, size, 3)))
  proprio = {
    "ee_pos": np.stack([t, np.full_like(t, k), 0.5 * t], -1),
    "ee_ori": np.stack([-t, t + 1.0, np.zeros_like(t)], -1),
    "gripper_states": np.stack([0.01 * t, -0.01 * t], -1),
    "joint_states": np.zeros((num_steps, 7)),
  }
  for key in drop:
    proprio.pop(key)
  actions = np.concatenate([t[:, None], np.full((num_steps, 1), k), np.tile(
    np.linspace(-1, 1, 5), (num_steps, 1)) * (1 + t[:, None])], -1)
  return episodes_lib.Episode(frames=frames, actions=actions, states=None, proprio=proprio,
                              language="", task="", source=("", f"demo_{k}"))


@pytest.fixture
def write_act_episodes(tmp_path):
  """``(name, lengths, size=16, language=..., drop=(), directory=tmp_path) -> path`` of one
  ``<name>_demo.hdf5`` with one demo per entry of ``lengths`` (``drop``: proprio keys left out)."""

  def write(name, lengths, size=16, language=None, drop=(), directory=None):
    path = (directory or tmp_path) / f"{name}_demo.hdf5"
    eps = [make_episode(k, n, size, drop) for k, n in enumerate(lengths)]
    attrs = {"language": language or f"do {name}", "task_name": name}
    return episode_writer.write_episode_file(path, eps, attrs, compression="none")

  return write


def draw_params(abstract, seed: int):
  """Random parameters shaped like ``abstract``: kernels N(0, 1/fan_in), biases N(0, 0.1^2),
  other vectors (norm gains) N(1, 0.1^2), as host NumPy arrays.

  NumPy draws: initialising the modules under XLA-CPU compiles one program per parameter shape
  (about 15 s each for the VAE and the DiT), most of a test file's budget. Unlike a fresh init
  (zero output projections), every weight is nonzero, so a video depends on the noise and on
  the condition frame.
  """
  rng = np.random.default_rng(seed)

  def draw(path, leaf):
    names = [str(getattr(p, "key", getattr(p, "name", p))) for p in path]
    name = names[-2] if names[-1] == "value" else names[-1]
    if name == "kernel" or (leaf.ndim > 1 and name not in ("bias", "scale", "gamma")):
      value = rng.standard_normal(leaf.shape) / math.sqrt(math.prod(leaf.shape[:-1]))
    elif name == "bias":
      value = 0.1 * rng.standard_normal(leaf.shape)
    else:
      value = 1.0 + 0.1 * rng.standard_normal(leaf.shape)
    return np.asarray(value, leaf.dtype)

  return jax.tree_util.tree_map_with_path(draw, abstract)


@pytest.fixture(scope="session")
def random_params():
  """``draw_params`` (fixtures are how test modules reach conftest helpers in importlib mode)."""
  return draw_params
