"""Reader of episode files in the collect layout (``docs/dataset_format.md``), with h5py.

One HDF5 file per task, ``/data/demo_<k>/{actions, states, obs/<camera>_rgb, obs/<proprio>, ...}``:
what ``python -m experiments.collect`` writes, what ``experiments.import_data`` converts LIBERO
HDF5 and LeRobot v2 data into, and (the same layout) LIBERO's original ``*_demo.hdf5`` files.
Images are returned upright: files whose ``/data`` attr ``macros_image_convention`` is
``"opengl"`` (bottom row first, LIBERO's own files) are flipped along H on read.

Opening a dataset reads only the file structure (names, shapes, attributes) and checks that every
demo is consistent; arrays are read on access. ``frames(i, camera, indices)`` reads just the
requested steps, which is what keyframe compression of long episodes needs.

d4m_jax never imports mjx_envs, so this module reads the layout with h5py directly.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import os
import re
import threading
from typing import Any, Mapping, Sequence

import numpy as np

_DEMO = re.compile(r"^demo_(\d+)$")
CONVENTIONS = ("opencv", "opengl")
# Demo-level arrays that are neither actions, states nor observations; read into ``extras``.
_EXTRA_KEYS = ("robot_states", "rewards", "dones", "gripper_accum")


def find_demo_files(path: str | os.PathLike) -> list[str]:
  """``path`` itself if it is a file, else every ``*_demo.hdf5`` below it (sorted).

  Hidden files (``.<name>.<random>.tmp`` partial appends) are never listed.

  Raises:
    FileNotFoundError: nothing matches (names the path).
  """
  path = os.fspath(path)
  if os.path.isfile(path):
    return [path]
  if not os.path.isdir(path):
    raise FileNotFoundError(f"episode dataset {path!r}: no such file or directory")
  files = sorted(
    f for f in glob.glob(os.path.join(path, "**", "*_demo.hdf5"), recursive=True)
    if not os.path.basename(f).startswith(".")
  )
  if not files:
    raise FileNotFoundError(f"episode dataset {path!r}: no *_demo.hdf5 files below it")
  return files


def attr_str(attrs: Mapping[str, Any], key: str, default: str | None = None) -> str | None:
  """A string attribute (h5py may hand back bytes or a NumPy string), or ``default``."""
  value = attrs.get(key, default)
  if isinstance(value, bytes):
    value = value.decode()
  if isinstance(value, np.generic):
    value = value.item()
  return value if value is None else str(value)


def attr_json(path: str, attrs: Mapping[str, Any], key: str) -> dict:
  """A JSON-object attribute (LIBERO's ``problem_info`` / ``env_args``), ``{}`` when absent.

  Raises:
    ValueError: present but not a JSON object (names the file and key).
  """
  text = attr_str(attrs, key)
  if text is None:
    return {}
  try:
    value = json.loads(text)
  except json.JSONDecodeError as e:
    raise ValueError(f"{path}: /data attr {key!r} is not valid JSON ({e}): {text[:80]!r}") from e
  if not isinstance(value, dict):
    raise ValueError(f"{path}: /data attr {key!r} is JSON {type(value).__name__}, expected object")
  return value


def task_language(path: str, attrs: Mapping[str, Any]) -> tuple[str, str]:
  """(task name, language instruction) of a demo file.

  The task is ``/data`` attr ``task_name`` or the file name without ``_demo.hdf5``. The language
  is attr ``language`` (what collect and the importers write), else LIBERO's
  ``problem_info["language_instruction"]``, else the task name with spaces (as OpenVLA rebuilds
  it for files without attributes).
  """
  base = os.path.basename(path)
  task = attr_str(attrs, "task_name") or (base[: -len("_demo.hdf5")] if base.endswith(
    "_demo.hdf5") else os.path.splitext(base)[0])
  language = attr_str(attrs, "language")
  if not language:
    language = attr_json(path, attrs, "problem_info").get("language_instruction")
  if isinstance(language, (list, tuple)):  # some LIBERO builds store a token list
    language = " ".join(language)
  return task, (language or task.replace("_", " "))


def is_image(ds) -> bool:
  """Whether an HDF5 dataset is an RGB image stack [T, H, W, 3] uint8."""
  return ds.ndim == 4 and ds.shape[-1] == 3 and ds.dtype == np.uint8


@dataclasses.dataclass(frozen=True)
class Episode:
  """One demonstration of T steps; step t pairs the observation before action t with it.

  Attributes:
    frames: camera name (``agentview_rgb``, ``eye_in_hand_rgb``, ...) -> [T, H, W, 3] uint8,
      upright (row 0 at the top).
    actions: [T, A] (A = 7 for LIBERO: dpos, drot, gripper).
    states: [T, S] simulator states (LIBERO: time, qpos, qvel) or None if the source has none.
    proprio: the other per-step observations, name -> [T, ...] (``joint_states``, ``ee_pos``,...).
    language: the instruction.
    task: the task name.
    source: (file path, demo key).
    extras: other per-step demo arrays (``robot_states``, ``rewards``, ``dones``, ...).
    attrs: the demo's HDF5 attributes (``num_samples``, ``init_state``, ...).
  """

  frames: Mapping[str, np.ndarray]
  actions: np.ndarray
  states: np.ndarray | None
  proprio: Mapping[str, np.ndarray]
  language: str
  task: str
  source: tuple[str, str]
  extras: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)
  attrs: Mapping[str, Any] = dataclasses.field(default_factory=dict)

  @property
  def num_steps(self) -> int:
    return int(self.actions.shape[0])


@dataclasses.dataclass(frozen=True)
class EpisodeInfo:
  """What indexing learned about one demo without reading its arrays."""

  file: str
  demo: str
  num_steps: int
  cameras: tuple[str, ...]
  frame_shape: tuple[int, int]  # (H, W) of the first camera, (0, 0) without cameras
  flip: bool  # stored bottom row first
  task: str
  language: str


def _check_demo(path: str, demo, key: str) -> tuple[int, tuple[str, ...]]:
  """(T, cameras) of ``/data/<key>`` after checking every per-step array has T rows."""
  where = f"/data/{key}"
  if "actions" not in demo:
    raise ValueError(f"{path}: {where} has no 'actions' dataset (has {sorted(demo)})")
  actions = demo["actions"]
  if actions.ndim != 2 or actions.shape[0] < 1:
    raise ValueError(f"{path}: {where}/actions has shape {actions.shape}, expected [T, A], T >= 1")
  t = int(actions.shape[0])
  n = demo.attrs.get("num_samples")
  if n is not None and int(n) != t:
    raise ValueError(f"{path}: {where} attr num_samples = {int(n)} but {where}/actions has shape "
                     f"{actions.shape} (T = {t})")
  for name in ("states",) + _EXTRA_KEYS:
    if name in demo and (demo[name].ndim < 1 or demo[name].shape[0] != t):
      raise ValueError(f"{path}: {where}/{name} has shape {demo[name].shape}, expected leading "
                       f"T = {t} (from {where}/actions {actions.shape})")
  cameras = []
  if "obs" in demo:
    for name, ds in demo["obs"].items():
      if not hasattr(ds, "shape"):
        continue
      if ds.ndim < 1 or ds.shape[0] != t:
        raise ValueError(f"{path}: {where}/obs/{name} has shape {ds.shape}, expected leading "
                         f"T = {t} (from {where}/actions {actions.shape})")
      if name.endswith("_rgb") or is_image(ds):
        if not is_image(ds):
          raise ValueError(f"{path}: {where}/obs/{name} has shape {ds.shape} dtype {ds.dtype}, "
                           "expected an image stack [T, H, W, 3] uint8")
        cameras.append(name)
  return t, tuple(sorted(cameras))


class EpisodeDataset:
  """Random access to the demos of one or more episode files (file-major, demo-number order).

  File handles are opened on first use and kept; ``close()`` (or a ``with`` block) releases them.
  Reads are serialised by a lock so a prefetch thread and the main thread may share a dataset.
  """

  def __init__(self, files: Sequence[str], image_convention: str | None = None):
    """Indexes ``files`` (structure and attributes only).

    Args:
      files: HDF5 episode files.
      image_convention: ``"opencv"`` / ``"opengl"`` for files without a
        ``macros_image_convention`` attr (e.g. OpenVLA's regenerated LIBERO files); None requires
        the attribute.

    Raises:
      ValueError: a file that is not HDF5, lacks ``/data`` or demos, has an unknown image
        convention, or a demo whose arrays disagree in length / shape (names file, key, shape).
    """
    import h5py  # pylint: disable=import-outside-toplevel

    if image_convention not in (None,) + CONVENTIONS:
      raise ValueError(f"image_convention must be one of {CONVENTIONS} or None, got "
                       f"{image_convention!r}")
    self.files = [os.fspath(f) for f in files]
    self._handles: dict[str, Any] = {}
    self._lock = threading.Lock()
    self.infos: list[EpisodeInfo] = []
    self.file_attrs: dict[str, dict[str, Any]] = {}
    for path in self.files:
      try:
        f = h5py.File(path, "r")
      except OSError as e:
        raise ValueError(f"{path}: not a readable HDF5 file ({e})") from e
      with f:
        if "data" not in f:
          raise ValueError(f"{path}: no /data group; not a LIBERO-layout episode file")
        attrs = dict(f["data"].attrs)
        convention = attr_str(attrs, "macros_image_convention") or image_convention
        if convention not in CONVENTIONS:
          raise ValueError(
            f"{path}: /data attr 'macros_image_convention' is {convention!r}, expected 'opencv' "
            "(upright) or 'opengl' (bottom row first); pass image_convention= for files "
            "without it")
        task, language = task_language(path, attrs)
        demos = sorted((k for k in f["data"] if _DEMO.match(k)), key=lambda k: int(k[5:]))
        if not demos:
          raise ValueError(f"{path}: /data has no demo_<k> groups (has {sorted(f['data'])})")
        for key in demos:
          t, cameras = _check_demo(path, f["data"][key], key)
          hw = tuple(f["data"][key]["obs"][cameras[0]].shape[1:3]) if cameras else (0, 0)
          self.infos.append(EpisodeInfo(path, key, t, cameras, hw, convention == "opengl",
                                        task, language))
        self.file_attrs[path] = attrs

  def __len__(self) -> int:
    return len(self.infos)

  def __enter__(self) -> "EpisodeDataset":
    return self

  def __exit__(self, *exc) -> None:
    self.close()

  def close(self) -> None:
    with self._lock:
      for f in self._handles.values():
        f.close()
      self._handles = {}

  def _demo(self, i: int):
    import h5py  # pylint: disable=import-outside-toplevel

    if not 0 <= i < len(self.infos):
      raise IndexError(f"episode {i} out of range [0, {len(self.infos)})")
    info = self.infos[i]
    if info.file not in self._handles:
      self._handles[info.file] = h5py.File(info.file, "r")
    return info, self._handles[info.file]["data"][info.demo]

  def __getitem__(self, i: int) -> Episode:
    """The whole episode ``i`` (every array read)."""
    with self._lock:
      info, demo = self._demo(int(i))
      frames, proprio = {}, {}
      for name, ds in demo["obs"].items() if "obs" in demo else ():
        if name in info.cameras:
          frames[name] = ds[:][:, ::-1] if info.flip else ds[:]  # h5py has no negative steps
        elif hasattr(ds, "shape"):
          proprio[name] = ds[:]
      return Episode(
        frames={k: np.ascontiguousarray(v) for k, v in frames.items()},
        actions=demo["actions"][:],
        states=demo["states"][:] if "states" in demo else None,
        proprio=proprio,
        language=info.language,
        task=info.task,
        source=(info.file, info.demo),
        extras={k: demo[k][:] for k in _EXTRA_KEYS if k in demo},
        attrs={k: (v.item() if isinstance(v, np.generic) else v) for k, v in demo.attrs.items()},
      )

  def frames(self, i: int, camera: str, indices: Sequence[int] | np.ndarray) -> np.ndarray:
    """Steps ``indices`` of one camera of episode ``i``, [len(indices), H, W, 3] uint8 upright.

    Only the requested rows are read; ``indices`` may repeat and be in any order.

    Raises:
      KeyError: the camera is not in the episode (lists the ones it has).
      IndexError: an index outside [0, T).
    """
    info = self.infos[int(i)]
    if camera not in info.cameras:
      raise KeyError(f"{info.file}: /data/{info.demo}/obs has no camera {camera!r} "
                     f"(cameras: {list(info.cameras)})")
    idx = np.asarray(indices, np.int64).reshape(-1)
    if idx.size and (idx.min() < 0 or idx.max() >= info.num_steps):
      raise IndexError(f"{info.file}: /data/{info.demo}: step indices must be in [0, "
                       f"{info.num_steps}), got [{idx.min()}, {idx.max()}]")
    # Each distinct step is read once, one row at a time: h5py's fancy indexing (ds[[...]])
    # builds a point selection that was ~65x slower than per-row reads for 9 frames.
    unique, inverse = np.unique(idx, return_inverse=True)
    with self._lock:
      _, demo = self._demo(int(i))
      ds = demo["obs"][camera]
      rows = (np.stack([ds[int(j)] for j in unique]) if unique.size
              else np.zeros((0,) + ds.shape[1:], np.uint8))
    out = rows[inverse]
    return np.ascontiguousarray(out[:, ::-1] if info.flip else out)


def open_episodes(path: str | os.PathLike, image_convention: str | None = None) -> EpisodeDataset:
  """An ``EpisodeDataset`` over one file or every ``*_demo.hdf5`` below a directory.

  Raises:
    FileNotFoundError: no such path or no episode files below it.
    ValueError: a corrupt or inconsistent file (see ``EpisodeDataset``).
  """
  return EpisodeDataset(find_demo_files(path), image_convention=image_convention)
