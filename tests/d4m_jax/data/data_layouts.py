"""Writers of small files in the exact source layouts the importers read (test helpers).

LIBERO's original HDF5 (``libero.md`` section 7.1: opengl images, ``problem_info`` / ``env_args``
JSON attributes, per-demo ``model_file`` / ``init_state``) and LeRobot v2 (``meta/info.json``,
``meta/episodes.jsonl``, ``meta/tasks.jsonl``, one parquet and one mp4 per camera per episode).
Frames are smooth gradients plus a moving square so lossy mp4 keeps them close.
"""

from __future__ import annotations

import json
import os

import numpy as np

NQ, NV = 5, 4


def frames(t: int, h: int = 16, w: int = 16, seed: int = 0) -> np.ndarray:
  """[T, H, W, 3] uint8: a per-clip colour gradient with a square moving right."""
  rng = np.random.default_rng(seed)
  ys, xs = np.meshgrid(np.linspace(0, 1, h), np.linspace(0, 1, w), indexing="ij")
  base = rng.uniform(40, 200, 3)
  out = np.empty((t, h, w, 3), np.float64)
  for i in range(t):
    img = base + 50 * np.stack([ys, xs, 1 - ys], -1)
    x0 = (i * 2) % (w - 4)
    img[h // 3 : h // 3 + 4, x0 : x0 + 4] = 250
    out[i] = img
  return np.clip(np.round(out), 0, 255).astype(np.uint8)


def libero_demo_arrays(t: int, seed: int) -> dict[str, np.ndarray]:
  """The per-step arrays of one LIBERO demo, images upright (the writer flips them)."""
  rng = np.random.default_rng(seed)
  return {
    "actions": rng.uniform(-1, 1, (t, 7)),
    "states": rng.normal(size=(t, 1 + NQ + NV)),
    "robot_states": rng.normal(size=(t, 9)),
    "obs/agentview_rgb": frames(t, seed=seed),
    "obs/eye_in_hand_rgb": frames(t, seed=seed + 100),
    "obs/gripper_states": rng.normal(size=(t, 2)),
    "obs/joint_states": rng.normal(size=(t, 7)),
    "obs/ee_pos": rng.normal(size=(t, 3)),
    "obs/ee_ori": rng.normal(size=(t, 3)),
  }


def write_libero_file(path: str, lengths: list[int], language: str = "pick up the bowl",
                      with_attrs: bool = True, seed: int = 0) -> list[dict[str, np.ndarray]]:
  """A LIBERO-layout ``*_demo.hdf5``; returns each demo's upright arrays."""
  import h5py

  os.makedirs(os.path.dirname(path), exist_ok=True)
  demos = []
  with h5py.File(path, "w") as f:
    data = f.create_group("data")
    if with_attrs:
      name = os.path.basename(path)[: -len("_demo.hdf5")]
      data.attrs["env_name"] = "LIBERO_Tabletop_Manipulation"
      data.attrs["problem_info"] = json.dumps({"problem_name": "libero_tabletop_manipulation",
                                               "domain_name": "robosuite",
                                               "language_instruction": language})
      data.attrs["macros_image_convention"] = "opengl"
      data.attrs["bddl_file_name"] = f"libero/bddl_files/libero_spatial/{name}.bddl"
      data.attrs["bddl_file_content"] = "(define (problem LIBERO_Tabletop_Manipulation))"
      data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Tabletop_Manipulation",
                                           "env_kwargs": {"camera_heights": 16}})
      data.attrs["num_demos"] = len(lengths)
      data.attrs["total"] = sum(lengths)
    for k, t in enumerate(lengths):
      arrays = libero_demo_arrays(t, seed + k)
      g = data.create_group(f"demo_{k}")
      if with_attrs:
        g.attrs["num_samples"] = t
        g.attrs["model_file"] = "<mujoco model='libero'/>"
        g.attrs["init_state"] = arrays["states"][0]
      for key, value in arrays.items():
        stored = value[:, ::-1] if key.endswith("_rgb") else value  # LIBERO: bottom row first
        g.create_dataset(key, data=stored)
      done = np.zeros(t, np.uint8)
      done[-1] = 1
      g.create_dataset("rewards", data=done)
      g.create_dataset("dones", data=done)
      demos.append(arrays)
  return demos


def write_lerobot(root: str, episodes: list[tuple[int, str]], h: int = 16, w: int = 16,
                  fps: int = 10, images: str = "video") -> list[dict[str, np.ndarray]]:
  """A LeRobot v2.1 dataset with ``observation.images.{image,wrist_image}`` cameras.

  Args:
    root: dataset root.
    episodes: (length, task) per episode.
    images: ``"video"`` (one mp4 per camera and episode) or ``"image"`` (PNG bytes in the
      parquet, as openpi's LIBERO conversion stores them).

  Returns:
    Per episode: ``action``, ``observation.state`` and the RGB frames written to each video.
  """
  import cv2
  import pyarrow as pa
  import pyarrow.parquet as pq

  cams = ("observation.images.image", "observation.images.wrist_image")
  tasks = sorted({task for _, task in episodes})
  features = {
    "action": {"dtype": "float32", "shape": [7], "names": None},
    "observation.state": {"dtype": "float32", "shape": [8], "names": None},
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
  }
  for cam in cams:
    features[cam] = {"dtype": images, "shape": [h, w, 3],
                     "names": ["height", "width", "channels"], "info": {"video.fps": fps}}
  info = {
    "codebase_version": "v2.1", "robot_type": "panda", "total_episodes": len(episodes),
    "total_frames": sum(t for t, _ in episodes), "total_tasks": len(tasks), "chunks_size": 1000,
    "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
    "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
    "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
    "features": features,
  }
  os.makedirs(os.path.join(root, "meta"), exist_ok=True)
  with open(os.path.join(root, "meta", "info.json"), "w") as f:
    json.dump(info, f)
  with open(os.path.join(root, "meta", "tasks.jsonl"), "w") as f:
    for i, task in enumerate(tasks):
      f.write(json.dumps({"task_index": i, "task": task}) + "\n")
  out, index = [], 0
  with open(os.path.join(root, "meta", "episodes.jsonl"), "w") as f:
    for e, (t, task) in enumerate(episodes):
      f.write(json.dumps({"episode_index": e, "tasks": [task], "length": t}) + "\n")
      rng = np.random.default_rng(e)
      action = rng.uniform(-1, 1, (t, 7)).astype(np.float32)
      state = rng.normal(size=(t, 8)).astype(np.float32)
      videos = [frames(t, h, w, seed=10 * e + c) for c in range(len(cams))]
      columns = {
        "action": pa.array(action.tolist(), pa.list_(pa.float32(), 7)),
        "observation.state": pa.array(state.tolist(), pa.list_(pa.float32(), 8)),
        "timestamp": pa.array((np.arange(t) / fps).astype(np.float32)),
        "frame_index": pa.array(np.arange(t)),
        "episode_index": pa.array(np.full(t, e)),
        "index": pa.array(np.arange(index, index + t)),
        "task_index": pa.array(np.full(t, tasks.index(task))),
      }
      if images == "image":
        for cam, video in zip(cams, videos):
          png = [cv2.imencode(".png", cv2.cvtColor(f, cv2.COLOR_RGB2BGR))[1].tobytes()
                 for f in video]
          columns[cam] = pa.array([{"bytes": b, "path": None} for b in png],
                                  pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
      table = pa.table(columns)
      index += t
      path = os.path.join(root, info["data_path"].format(episode_chunk=0, episode_index=e))
      os.makedirs(os.path.dirname(path), exist_ok=True)
      pq.write_table(table, path)
      ep = {"action": action, "observation.state": state}
      for cam, video in zip(cams, videos):
        if images == "video":
          vpath = os.path.join(root, info["video_path"].format(episode_chunk=0, video_key=cam,
                                                               episode_index=e))
          write_mp4(vpath, video, fps)
        ep[cam] = video
      out.append(ep)
  return out


def write_mp4(path: str, video: np.ndarray, fps: int = 10) -> None:
  """RGB [T, H, W, 3] uint8 -> mp4 (OpenCV ``mp4v``)."""
  import cv2

  os.makedirs(os.path.dirname(path), exist_ok=True)
  writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, video.shape[2:0:-1])
  for frame in video:
    writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
  writer.release()
