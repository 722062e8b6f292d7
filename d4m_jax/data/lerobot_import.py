"""Imports LeRobot v2 datasets (parquet + mp4, ``libero.md`` section 7.3) into the collect layout.

Input (LeRobot ``codebase_version`` v2.0 / v2.1; v3 packs many episodes per file and is refused)::

  <src>/meta/info.json          fps, features, data_path / video_path templates, chunks_size
  <src>/meta/episodes.jsonl     {"episode_index", "tasks": [str], "length"} per line
  <src>/meta/tasks.jsonl        {"task_index", "task"} per line
  <src>/data/chunk-000/episode_000000.parquet              one row per frame
  <src>/videos/chunk-000/<camera key>/episode_000000.mp4   one video per camera and episode

Features of dtype ``video`` are decoded from the mp4s (OpenCV), ``image`` features from the
PNG/JPEG bytes in the parquet; ``action`` (or openpi's ``actions``) becomes ``actions``,
``next.*`` / reward / done signals go to the demo-level extras, every other feature becomes
``obs/<last name component>`` (``observation.state`` -> ``obs/state``), and the bookkeeping
columns (``timestamp``, ``frame_index``, ``episode_index``, ``index``, ``task_index``) are
dropped. Cameras are renamed by ``camera_map`` (default: LIBERO ports' ``image`` /
``wrist_image`` / ``image2`` -> ``agentview_rgb`` / ``eye_in_hand_rgb``, anything else
``<last component>_rgb``). LeRobot frames are upright; LIBERO copies are in addition
mirrored left-right relative to a pinhole render (``docs/dataset_format.md``), which
``flip="horizontal"`` undoes.

Episodes are grouped by instruction into ``<out>/<suite>/<task>_demo.hdf5``, ``<task>`` the
instruction in lower case with non-alphanumerics as ``_``. Every episode's row count, frame
index, video length and frame size is checked against the metadata as it is decoded; errors name
the file, the key and both shapes. Each output file is written atomically, so an error leaves the
files of the instructions already converted and nothing of the one in progress.
"""

from __future__ import annotations

import collections
import json
import os
import re
from typing import Any, Callable, Mapping

import numpy as np

from d4m_jax.data import episode_writer
from d4m_jax.data import episodes as episodes_lib

DEFAULT_CAMERA_MAP = {
  "image": "agentview_rgb",
  "agentview_image": "agentview_rgb",
  "wrist_image": "eye_in_hand_rgb",
  "image2": "eye_in_hand_rgb",
  "eye_in_hand_image": "eye_in_hand_rgb",
}
_BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")
_EPISODE_SIGNALS = ("reward", "done", "is_terminal", "is_first", "is_last", "discount")
_FLIPS = {
  "none": lambda x: x,
  "horizontal": lambda x: x[:, :, ::-1],
  "vertical": lambda x: x[:, ::-1],
  "rotate180": lambda x: x[:, ::-1, ::-1],
}


def task_slug(language: str) -> str:
  """File-name form of an instruction: lower case, runs of non-alphanumerics -> ``_``."""
  return re.sub(r"[^a-z0-9]+", "_", language.lower()).strip("_") or "task"


def camera_name(key: str, camera_map: Mapping[str, str]) -> str:
  """Output ``obs/`` name of a LeRobot image feature key."""
  if key in camera_map:
    return camera_map[key]
  last = key.split(".")[-1]
  if last in camera_map:
    return camera_map[last]
  return last if last.endswith("_rgb") else f"{last}_rgb"


def _read_jsonl(path: str) -> list[dict]:
  if not os.path.isfile(path):
    raise FileNotFoundError(f"LeRobot dataset: missing {path}")
  rows = []
  with open(path) as f:
    for n, line in enumerate(f, 1):
      if line.strip():
        try:
          rows.append(json.loads(line))
        except json.JSONDecodeError as e:
          raise ValueError(f"{path}: line {n} is not JSON ({e})") from e
  return rows


def read_meta(src: str) -> tuple[dict, list[dict], dict[int, str]]:
  """(info, episodes, task_index -> task) of a LeRobot v2 dataset.

  Raises:
    FileNotFoundError: a missing metadata file.
    ValueError: not v2, or a metadata field missing (names file and key).
  """
  info_path = os.path.join(src, "meta", "info.json")
  if not os.path.isfile(info_path):
    raise FileNotFoundError(f"LeRobot dataset: missing {info_path}")
  with open(info_path) as f:
    info = json.load(f)
  version = str(info.get("codebase_version", ""))
  if not version.startswith("v2"):
    raise ValueError(f"{info_path}: codebase_version {version!r}; only LeRobot v2.x (one parquet "
                     "and one mp4 per episode) is supported")
  for key in ("features", "data_path", "fps"):
    if key not in info:
      raise ValueError(f"{info_path}: missing key {key!r}")
  episodes = _read_jsonl(os.path.join(src, "meta", "episodes.jsonl"))
  for row in episodes:
    for key in ("episode_index", "length"):
      if key not in row:
        raise ValueError(f"{src}/meta/episodes.jsonl: an entry lacks {key!r}: {row}")
  tasks = {int(r["task_index"]): str(r["task"])
           for r in _read_jsonl(os.path.join(src, "meta", "tasks.jsonl"))}
  return info, episodes, tasks


def _video_hw(key: str, feature: Mapping[str, Any], where: str) -> tuple[int, int]:
  shape, names = list(feature.get("shape", ())), feature.get("names") or []
  if len(shape) != 3:
    raise ValueError(f"{where}: features[{key!r}].shape is {shape}, expected 3 entries")
  if "height" in names and "width" in names:
    return int(shape[names.index("height")]), int(shape[names.index("width")])
  return (shape[1], shape[2]) if shape[0] == 3 else (shape[0], shape[1])


def _decode_video(path: str, key: str, length: int, hw: tuple[int, int]) -> np.ndarray:
  import cv2  # pylint: disable=import-outside-toplevel

  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: missing video of {key!r}")
  cap = cv2.VideoCapture(path)
  frames = []
  try:
    while True:
      ok, frame = cap.read()
      if not ok:
        break
      frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
  finally:
    cap.release()
  if len(frames) != length:
    raise ValueError(f"{path}: video {key!r} has {len(frames)} frames, expected {length} (episode "
                     "length in meta/episodes.jsonl and parquet rows)")
  video = np.stack(frames)
  if video.shape[1:3] != tuple(hw):
    raise ValueError(f"{path}: video {key!r} frames are {video.shape[1:3]}, meta/info.json "
                     f"features[{key!r}] says {tuple(hw)}")
  return video


def _decode_images(column: list, key: str, where: str) -> np.ndarray:
  import cv2  # pylint: disable=import-outside-toplevel

  out = []
  for n, cell in enumerate(column):
    data = cell.get("bytes") if isinstance(cell, dict) else cell
    img = cv2.imdecode(np.frombuffer(data or b"", np.uint8), cv2.IMREAD_COLOR) if data else None
    if img is None:
      raise ValueError(f"{where}: column {key!r} row {n} is not a decodable image")
    out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
  return np.stack(out)


def _column(table, key: str, length: int, feature: Mapping[str, Any], where: str) -> np.ndarray:
  values = table.column(key).to_pylist()
  arr = np.asarray(values, dtype=np.dtype(feature.get("dtype", "float32")))
  if arr.ndim == 1:
    arr = arr[:, None]
  want = tuple(feature.get("shape", arr.shape[1:]))
  if arr.shape != (length,) + want:
    raise ValueError(f"{where}: column {key!r} has shape {arr.shape}, expected ({length}, "
                     f"{', '.join(map(str, want))}) from meta/info.json features")
  return arr


def read_episode(src: str, info: dict, row: dict, tasks: Mapping[int, str],
                 camera_map: Mapping[str, str], flip: str) -> episodes_lib.Episode:
  """One LeRobot episode as an ``Episode`` (frames decoded, arrays checked)."""
  import pyarrow.parquet as pq  # pylint: disable=import-outside-toplevel

  index, length = int(row["episode_index"]), int(row["length"])
  chunk = index // int(info.get("chunks_size", 1000))
  path = os.path.join(src, info["data_path"].format(episode_chunk=chunk, episode_index=index))
  try:
    table = pq.read_table(path)
  except (OSError, ValueError) as e:  # pyarrow raises ArrowInvalid (a ValueError) on bad files
    raise ValueError(f"{path}: not a readable parquet file ({e})") from e
  if table.num_rows != length:
    raise ValueError(f"{path}: {table.num_rows} rows, but meta/episodes.jsonl gives episode "
                     f"{index} length {length}")
  if "frame_index" in table.column_names:
    order = np.asarray(table.column("frame_index").to_pylist())
    if not np.array_equal(order, np.arange(length)):
      raise ValueError(f"{path}: column 'frame_index' is not 0 .. {length - 1}")
  language = None
  if "task_index" in table.column_names and tasks:
    t = int(table.column("task_index")[0].as_py())
    if t not in tasks:
      raise ValueError(f"{path}: task_index {t} not in meta/tasks.jsonl ({sorted(tasks)})")
    language = tasks[t]
  language = language or (row.get("tasks") or [""])[0]
  if not language:
    raise ValueError(f"{path}: no task for episode {index} (task_index column / episodes.jsonl)")
  frames, proprio, extras, actions = {}, {}, {}, None
  for key, feature in info["features"].items():
    dtype = feature.get("dtype")
    if key in _BOOKKEEPING:
      continue
    if dtype == "video":
      if "video_path" not in info:
        raise ValueError(f"{src}/meta/info.json: video feature {key!r} but no 'video_path'")
      video_file = os.path.join(src, info["video_path"].format(
        episode_chunk=chunk, video_key=key, episode_index=index))
      hw = _video_hw(key, feature, f"{src}/meta/info.json")
      frames[camera_name(key, camera_map)] = _decode_video(video_file, key, length, hw)
    elif dtype == "image":
      if key not in table.column_names:
        raise ValueError(f"{path}: missing image column {key!r} (has {table.column_names})")
      frames[camera_name(key, camera_map)] = _decode_images(table.column(key).to_pylist(), key,
                                                            path)
    else:
      if key not in table.column_names:
        raise ValueError(f"{path}: missing column {key!r} listed in meta/info.json features "
                         f"(has {table.column_names})")
      arr = _column(table, key, length, feature, path)
      if key in ("action", "actions"):
        actions = arr
      elif key.startswith("next.") or key in _EPISODE_SIGNALS:
        extras[key.replace(".", "_")] = arr
      else:  # observation.state -> state; openpi's top-level "state" stays "state"
        proprio[key.split(".")[-1]] = arr
  if actions is None:
    raise ValueError(f"{src}/meta/info.json: no 'action' / 'actions' feature")
  frames = {k: np.ascontiguousarray(_FLIPS[flip](v)) for k, v in frames.items()}
  return episodes_lib.Episode(
    frames=frames, actions=actions, states=None, proprio=proprio, language=language,
    task=task_slug(language), source=(path, f"episode_{index:06d}"), extras=extras,
    attrs={"episode_index": index, "source_file": path},
  )


def import_lerobot(
  src: str | os.PathLike,
  out_dir: str | os.PathLike,
  *,
  suite: str = "lerobot",
  camera_map: Mapping[str, str] | None = None,
  flip: str = "none",
  compression: str = "gzip",
  on_episode: Callable[[], Any] | None = None,
) -> dict:
  """Converts a LeRobot v2 dataset directory; one output file per instruction.

  Args:
    src: the dataset root (holding ``meta/``, ``data/``, ``videos/``).
    out_dir: output root; files go to ``<out_dir>/<suite>/<task>_demo.hdf5``.
    suite: output sub-folder.
    camera_map: LeRobot feature key (or its last component) -> output camera name; merged over
      ``DEFAULT_CAMERA_MAP``.
    flip: ``"none"``, ``"horizontal"``, ``"vertical"`` or ``"rotate180"`` applied to every frame.
    compression: image compression of the output.
    on_episode: called after each episode is written.

  Returns:
    Summary ``{"format", "source", "out", "episodes", "steps", "fps", "files": [...]}``.

  Raises:
    FileNotFoundError: missing metadata, parquet or video files.
    ValueError: inconsistent files (names file, key and both shapes).
  """
  if flip not in _FLIPS:
    raise ValueError(f"flip must be one of {sorted(_FLIPS)}, got {flip!r}")
  src = os.fspath(src)
  info, episodes, tasks = read_meta(src)
  cmap = {**DEFAULT_CAMERA_MAP, **(camera_map or {})}
  # Group episode rows by instruction: the task of an episode is in its parquet (task_index),
  # with episodes.jsonl's "tasks" as the fallback; read it without decoding any video.
  import pyarrow.parquet as pq  # pylint: disable=import-outside-toplevel

  groups: dict[str, list[dict]] = collections.defaultdict(list)
  for row in episodes:
    language = (row.get("tasks") or [None])[0]
    if language is None:
      index = int(row["episode_index"])
      chunk = index // int(info.get("chunks_size", 1000))
      path = os.path.join(src, info["data_path"].format(episode_chunk=chunk, episode_index=index))
      language = tasks.get(int(pq.read_table(path, columns=["task_index"]).column(0)[0].as_py()))
    groups[str(language)].append(row)
  summary = {"format": "lerobot_v2", "source": src, "out": os.fspath(out_dir), "episodes": 0,
             "steps": 0, "fps": info["fps"], "files": []}
  for language, rows in sorted(groups.items()):
    slug = task_slug(language)

    def stream(rows=rows):
      for row in rows:
        yield read_episode(src, info, row, tasks, cmap, flip)
        if on_episode is not None:
          on_episode()

    attrs = {
      "language": language, "bddl_language": language, "task_name": slug, "suite": suite,
      "problem_info": {"problem_name": slug, "domain_name": "lerobot",
                       "language_instruction": language},
      "env_args": {"type": "lerobot", "env_name": f"{suite}/{slug}",
                   "robot_type": info.get("robot_type"), "fps": info["fps"]},
      "fps": float(info["fps"]), "source_format": "lerobot_v2", "source_file": os.path.abspath(src),
    }
    dest = os.path.join(os.fspath(out_dir), suite, f"{slug}_demo.hdf5")
    episode_writer.write_episode_file(dest, stream(), attrs, compression=compression)
    steps = sum(int(r["length"]) for r in rows)
    summary["files"].append({"path": dest, "task": slug, "language": language,
                             "episodes": len(rows), "steps": steps})
    summary["episodes"] += len(rows)
    summary["steps"] += steps
  return summary
