"""Writes episodes as a collect-layout HDF5 file (``docs/dataset_format.md``), atomically.

The importers (``d4m_jax.data.libero_import``, ``d4m_jax.data.lerobot_import``) use this to turn
other datasets into the layout ``d4m_jax.data.episodes`` reads. Frames are stored upright
(``macros_image_convention = "opencv"``), one gzip-1 chunk per frame as collect does. The file is
built in a hidden temporary sibling (``.<name>.<random>.tmp``, which readers never list) and
``os.replace``d over the destination, so a crash leaves either no file or a complete one.
"""

from __future__ import annotations

import json
import os
from typing import Any, Iterable, Mapping

import numpy as np

from d4m_jax.data import atomic
from d4m_jax.data import episodes as episodes_lib

FORMAT = "d4m_jax.imported_episodes"
FORMAT_VERSION = 1


def _attr_value(value: Any) -> Any:
  # HDF5 attributes take scalars, strings and arrays; dicts and non-numeric lists go in as JSON.
  numeric = isinstance(value, (list, tuple)) and value and all(
    isinstance(v, (int, float)) for v in value)
  return json.dumps(value) if isinstance(value, (dict, list, tuple)) and not numeric else value


def _check(ep: episodes_lib.Episode, k: int, path: str) -> None:
  t = ep.num_steps
  per_step = {"actions": ep.actions, "states": ep.states, **{f"obs/{n}": v for n, v in
              {**ep.frames, **ep.proprio}.items()}, **ep.extras}
  for name, value in per_step.items():
    if value is not None and (np.ndim(value) < 1 or np.shape(value)[0] != t):
      raise ValueError(f"{path}: episode {k} ({ep.source}) {name} has shape {np.shape(value)}, "
                       f"expected leading T = {t} (from actions {np.shape(ep.actions)})")
  for name, value in ep.frames.items():
    if value.ndim != 4 or value.shape[-1] != 3 or value.dtype != np.uint8:
      raise ValueError(f"{path}: episode {k} ({ep.source}) frames[{name!r}] has shape "
                       f"{value.shape} dtype {value.dtype}, expected [T, H, W, 3] uint8")


def write_episode_file(
  path: str | os.PathLike,
  episodes: Iterable[episodes_lib.Episode],
  file_attrs: Mapping[str, Any],
  *,
  compression: str = "gzip",
) -> str:
  """Writes ``episodes`` as ``/data/demo_0 ..`` of one file, replacing ``path`` atomically.

  Args:
    path: destination ``<task>_demo.hdf5``.
    episodes: the demos (any iterable: each is written as it arrives, so a generator keeps one
      episode in memory at a time); frames upright.
    file_attrs: ``/data`` attributes (``problem_info``, ``env_args``, ``language``, ``suite``,
      ``task_name``, ...); dicts and lists are stored as JSON. ``format``, ``num_demos``,
      ``total`` and ``macros_image_convention`` are set here.
    compression: ``"gzip"`` (level 1) or ``"none"`` for the image stacks.

  Returns:
    The path.

  Raises:
    ValueError: no episodes, an unknown compression, or an episode whose arrays disagree in
      length or are not uint8 images (names the episode and array).
  """
  import h5py  # pylint: disable=import-outside-toplevel

  path = os.fspath(path)
  opts = {"gzip": {"compression": "gzip", "compression_opts": 1}, "none": {}}
  if compression not in opts:
    raise ValueError(f"compression must be one of {sorted(opts)}, got {compression!r}")
  with atomic.atomic_path(path) as tmp:
    with h5py.File(tmp, "w") as f:
      data = f.create_group("data")
      for key, value in file_attrs.items():
        data.attrs[key] = _attr_value(value)
      data.attrs["format"] = FORMAT
      data.attrs["format_version"] = FORMAT_VERSION
      data.attrs["macros_image_convention"] = "opencv"
      num, total = 0, 0
      for k, ep in enumerate(episodes):
        _check(ep, k, path)
        num, total = num + 1, total + ep.num_steps
        g = data.create_group(f"demo_{k}")
        for key, value in ep.attrs.items():
          g.attrs[key] = _attr_value(value)
        g.attrs["num_samples"] = ep.num_steps
        g.create_dataset("actions", data=np.asarray(ep.actions))
        if ep.states is not None:
          g.create_dataset("states", data=np.asarray(ep.states))
        for key, value in ep.extras.items():
          g.create_dataset(key, data=np.asarray(value))
        obs = g.create_group("obs")
        for key, value in ep.frames.items():
          obs.create_dataset(key, data=value, chunks=(1,) + value.shape[1:], **opts[compression])
        for key, value in ep.proprio.items():
          obs.create_dataset(key, data=np.asarray(value))
      if not num:
        raise ValueError(f"write_episode_file({path}): no episodes to write")
      data.attrs["num_demos"] = num
      data.attrs["total"] = total
  return path
