"""LIBERO-layout HDF5 demonstration files: episode arrays, atomic appends, resume bookkeeping.

One file per task, `<out>/<suite>/<task>_demo.hdf5`, laid out like LIBERO's original datasets
(shared/specs/libero.md section 7.1) plus our own attributes; `docs/dataset_format.md` is the
full description. Appending is atomic: the file is copied to a hidden temporary sibling
(`.<name>.<random>.tmp`), the new demos are added there, and `os.replace` swaps it in, so a
reader (or a crash) only ever sees the old or the new complete file. Leftover temporaries of a
killed run are removed by `remove_stale_temporaries`.

h5py is imported lazily (only data collection needs it).
"""

from __future__ import annotations

import dataclasses
import glob
import os
import shutil
import tempfile
from typing import Any, Mapping, Sequence

import numpy as np

FORMAT = "mjx_envs.libero_hdf5"
FORMAT_VERSION = 1
# Attributes of /data that must agree between a file and a run that appends to it.
RESUME_KEYS = ("format", "format_version", "suite", "task_name", "policy", "seed", "image_size",
               "macros_image_convention", "max_steps", "num_noop", "action_noise", "keep_failed")
IMAGE_KEYS = ("agentview_rgb", "eye_in_hand_rgb")


class DatasetFileError(ValueError):
  """A dataset file that cannot be appended to (foreign, corrupt, or made with other settings)."""


@dataclasses.dataclass(frozen=True)
class Episode:
  """One demonstration of T policy steps (numpy arrays, time-major).

  Attributes:
    actions: [T, 7] actions sent (after clipping to [-1, 1]).
    states: [T, 1 + nq + nv] float64 sim state before each action: time, qpos, qvel.
    robot_states: [T, 9] float64 = gripper_qpos (2), eef_pos (3), eef_quat xyzw (4).
    obs: name -> [T, ...]: `agentview_rgb`, `eye_in_hand_rgb` [T, H, W, 3] uint8, `joint_states`
      [T, 7], `gripper_states` [T, 2], `ee_pos` [T, 3], `ee_ori` [T, 3] (axis-angle),
      `ee_states` [T, 6] (ee_pos, ee_ori).
    final_obs: the same names, [1, ...], observed after the last action (the success frame).
    gripper_accum: [T, 2] the gripper controller's accumulator before each action (with
      `states` and the init row this is the full controller state, for exact replay).
    success: whether the task succeeded at the last step.
    attrs: per-demo attributes (init_index, attempt, init_row, ...).
  """

  actions: np.ndarray
  states: np.ndarray
  robot_states: np.ndarray
  obs: Mapping[str, np.ndarray]
  final_obs: Mapping[str, np.ndarray]
  gripper_accum: np.ndarray
  success: bool
  attrs: Mapping[str, Any]

  @property
  def num_samples(self) -> int:
    return int(self.actions.shape[0])


def quat_to_axis_angle(quat_xyzw: np.ndarray) -> np.ndarray:
  """[..., 4] unit quaternions (x, y, z, w) -> [..., 3] axis * angle, as robosuite's
  `quat2axisangle` (w clipped to [-1, 1]; zero rotation for angles ~0)."""
  q = np.asarray(quat_xyzw, np.float64)
  w = np.clip(q[..., 3], -1.0, 1.0)
  den = np.sqrt(np.maximum(1.0 - w * w, 0.0))
  angle = 2.0 * np.arccos(w)
  safe = np.where(den > 1e-8, den, 1.0)
  return np.where((den > 1e-8)[..., None], q[..., :3] * (angle / safe)[..., None], 0.0)


def demo_file_path(out_dir: str, suite: str, task: str) -> str:
  """`<out_dir>/<suite>/<task>_demo.hdf5`, LIBERO's file naming."""
  return os.path.join(out_dir, suite, f"{task}_demo.hdf5")


def _temp_pattern(path: str) -> str:
  return os.path.join(os.path.dirname(path), f".{os.path.basename(path)}.*.tmp")


def remove_stale_temporaries(path: str) -> list[str]:
  """Deletes temporaries a killed append to `path` left behind; returns their paths.

  Only one writer per file may run at a time (a concurrent writer's temporary would be deleted).
  """
  stale = sorted(glob.glob(_temp_pattern(path)))
  for p in stale:
    os.remove(p)
  return stale


def read_progress(path: str, expected: Mapping[str, Any] | None = None) -> dict[str, int]:
  """Demo count and attempt bookkeeping of an existing file (zeros if there is none).

  Args:
    path: the task's demo file.
    expected: attribute values the file must have (the `RESUME_KEYS` of the current run).

  Returns:
    {"num_demos", "total", "next_attempt", "attempts", "attempt_successes"}.

  Raises:
    DatasetFileError: unreadable file, not ours, or an attribute that differs from `expected`
      (the message names the file, the key and both values).
  """
  import h5py  # pylint: disable=import-outside-toplevel

  keys = ("num_demos", "total", "next_attempt", "attempts", "attempt_successes")
  if not os.path.exists(path):
    return {k: 0 for k in keys}
  try:
    with h5py.File(path, "r") as f:
      attrs = dict(f["data"].attrs)
  except (OSError, KeyError) as e:
    raise DatasetFileError(f"{path}: not a readable demo file with a /data group ({e})") from e
  if attrs.get("format") != FORMAT:
    raise DatasetFileError(f"{path}: /data attr 'format' is {attrs.get('format')!r}, expected "
                           f"{FORMAT!r}; refusing to append to a file this writer did not make")
  for key, value in (expected or {}).items():
    have = attrs.get(key)
    if isinstance(have, np.generic):
      have = have.item()
    if have != value:
      raise DatasetFileError(f"{path}: /data attr {key!r} is {have!r} but this run has {value!r}; "
                             "use the same settings to resume, or another output directory")
  return {k: int(attrs.get(k, 0)) for k in keys}


# Image compression: gzip level 1 keeps ~12% of the bytes of our flat-shaded 128^2 frames at
# ~0.7 ms per frame on one core (level 4: ~10% at ~2x the time; lzf: ~17%, h5py-only filter).
COMPRESSION = {"gzip": {"compression": "gzip", "compression_opts": 1},
               "lzf": {"compression": "lzf"}, "none": {}}


def _write_array(group, name: str, x: np.ndarray, compression: str) -> None:
  x = np.asarray(x)
  if x.dtype == np.uint8 and x.ndim == 4:  # image stacks: one chunk per frame
    group.create_dataset(name, data=x, chunks=(1,) + x.shape[1:], **COMPRESSION[compression])
  else:
    group.create_dataset(name, data=x)


def _write_demo(data, name: str, ep: Episode, compression: str) -> None:
  g = data.create_group(name)
  g.attrs["num_samples"] = ep.num_samples
  g.attrs["success"] = bool(ep.success)
  for key, value in ep.attrs.items():
    g.attrs[key] = value
  t = ep.num_samples
  done = np.zeros(t, np.uint8)
  done[-1] = 1 if ep.success else 0
  for key, value in (("actions", ep.actions), ("states", ep.states),
                     ("robot_states", ep.robot_states), ("gripper_accum", ep.gripper_accum)):
    _write_array(g, key, np.asarray(value, np.float64), "none")
  _write_array(g, "rewards", done, "none")
  _write_array(g, "dones", done.copy(), "none")
  for group_name, obs in (("obs", ep.obs), ("final_obs", ep.final_obs)):
    og = g.create_group(group_name)
    for key, value in obs.items():
      value = np.asarray(value)
      _write_array(og, key, value if value.dtype == np.uint8 else value.astype(np.float64),
                   compression)


def append_demos(
  path: str,
  demos: Sequence[Episode],
  file_attrs: Mapping[str, Any],
  progress: Mapping[str, int],
  *,
  model_mjb: bytes | None = None,
  compression: str = "gzip",
) -> None:
  """Appends `demos` as `/data/demo_<k>` (k continuing the existing count), atomically.

  Args:
    path: the task's demo file (created if missing).
    demos: episodes to add (may be empty: then only `progress` is updated).
    file_attrs: /data attributes, written when the file is created (must include `RESUME_KEYS`).
    progress: {"next_attempt", "attempts", "attempt_successes"} after these demos.
    model_mjb: the compiled model (`mujoco.mj_saveModel`), stored once as /data/model_mjb.
    compression: image compression, a key of `COMPRESSION` ("gzip" level 1, "lzf", "none").

  Raises:
    DatasetFileError: the existing file is not ours or was made with other settings.
    ValueError: unknown compression.
  """
  import h5py  # pylint: disable=import-outside-toplevel

  if compression not in COMPRESSION:
    raise ValueError(f"compression must be one of {sorted(COMPRESSION)}, got {compression!r}")
  read_progress(path, {k: file_attrs[k] for k in RESUME_KEYS if k in file_attrs})
  directory = os.path.dirname(os.path.abspath(path))
  os.makedirs(directory, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{os.path.basename(path)}.", suffix=".tmp")
  os.close(fd)
  try:
    if os.path.exists(path):
      shutil.copyfile(path, tmp)
      mode = "r+"
    else:
      mode = "w"
    with h5py.File(tmp, mode) as f:
      data = f.require_group("data")
      if mode == "w":
        for key, value in file_attrs.items():
          data.attrs[key] = value
        data.attrs["num_demos"] = 0
        data.attrs["total"] = 0
        if model_mjb is not None:
          data.create_dataset("model_mjb", data=np.frombuffer(model_mjb, np.uint8))
      start = int(data.attrs["num_demos"])
      for k, ep in enumerate(demos):
        _write_demo(data, f"demo_{start + k}", ep, compression)
      data.attrs["num_demos"] = start + len(demos)
      data.attrs["total"] = int(data.attrs["total"]) + sum(ep.num_samples for ep in demos)
      for key in ("next_attempt", "attempts", "attempt_successes"):
        data.attrs[key] = int(progress[key])
    with open(tmp, "rb+") as f:
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise
  # Make the rename itself durable.
  dir_fd = os.open(directory, os.O_RDONLY)
  try:
    os.fsync(dir_fd)
  finally:
    os.close(dir_fd)


__all__ = [
  "COMPRESSION",
  "DatasetFileError",
  "Episode",
  "FORMAT",
  "FORMAT_VERSION",
  "IMAGE_KEYS",
  "RESUME_KEYS",
  "append_demos",
  "demo_file_path",
  "quat_to_axis_angle",
  "read_progress",
  "remove_stale_temporaries",
]
