"""Shared tokenizer fixtures: a small VAE with random parameters of the init's scale.

A fresh VAE has a zero attention output projection (as upstream), which would hide the
attention path from the equivalence and causality tests, so the fixture draws every parameter
at random instead: kernels N(0, 1/fan_in), RMS-norm gains 1 + N(0, 0.2^2), biases N(0, 0.1^2).
The draws are NumPy ones on the abstract tree: initialising under XLA-CPU would compile a
program per parameter shape and take most of this directory's time budget.
"""

import math

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from d4m_jax.tokenizer import config as tok_config
from d4m_jax.tokenizer import vae, video_data

# Wan2.1's structure (4 levels, temporal downsampling at levels 2 and 3, 16 latent channels) at
# base width 4: every code path of the full model, small enough to compile quickly on a CPU.
SMALL = dict(base_dim=4, num_res_blocks=1)


def random_params(abstract, seed: int):
  """A parameter tree shaped like ``abstract`` (ShapeDtypeStructs) with random values."""
  rng = np.random.default_rng(seed)

  def draw(path, leaf):
    name = str(getattr(path[-1], "key", path[-1]))
    if leaf.ndim > 1:
      value = rng.standard_normal(leaf.shape) / math.sqrt(math.prod(leaf.shape[:-1]))
    elif name == "gamma":
      value = 1.0 + 0.2 * rng.standard_normal(leaf.shape)
    else:
      value = 0.1 * rng.standard_normal(leaf.shape)
    return jnp.asarray(value, leaf.dtype)

  return jax.tree_util.tree_map_with_path(draw, abstract)


@pytest.fixture(scope="session")
def small_cfg():
  return tok_config.tiny_config(**SMALL)


@pytest.fixture(scope="session")
def small_vae(small_cfg):
  """(graphdef, params) of the small config with random parameters."""
  graphdef, abstract = vae.init_abstract(small_cfg)
  return graphdef, random_params(abstract, 1)


@pytest.fixture(scope="session")
def random_video():
  """``(shape, seed) -> uint8 [B, T, H, W, 3]`` of independent uniform pixels."""

  def make(shape, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=shape, dtype=np.uint8)

  return make


@pytest.fixture(scope="session")
def write_episodes():
  """``(path, num_demos=3, frames=12, size=16, convention="opencv") -> clips`` writing the
  camera streams of synthetic clips in ``docs/dataset_format.md``'s layout; returns the clips
  [num_demos, frames, size, size, 3] as stored (so bottom row first for ``"opengl"``)."""

  def write(path, num_demos=3, frames=12, size=16, convention="opencv"):
    clips = video_data.SyntheticVideos(batch_size=num_demos, frames=frames, height=size,
                                       width=size, seed=5).batch(0)["video"]
    with h5py.File(path, "w") as f:
      data = f.create_group("data")
      data.attrs["macros_image_convention"] = convention
      data.attrs["num_demos"] = num_demos
      for k in range(num_demos):
        demo = data.create_group(f"demo_{k}")
        demo.attrs["num_samples"] = frames
        demo.create_dataset("actions", data=np.zeros((frames, 7)))
        demo.create_dataset("obs/agentview_rgb", data=clips[k])
        demo.create_dataset("obs/eye_in_hand_rgb", data=clips[k][:, ::-1])
    return clips

  return write
