"""Files of a reconstruction report: GT | reconstruction images and videos, JSON, all atomic.

``comparison_grid`` lays clips out one per row; each row shows, for every selected frame, the
ground-truth frame with its reconstruction immediately to its right, pairs separated by white
gaps. ``write_png`` / ``write_mp4`` / ``write_json`` write into a hidden temporary sibling and
``os.replace`` it over the target, so a reader never sees a partial file.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

from d4m_jax.data import atomic

_GAP = 2  # white pixels between frame pairs and between clips


def comparison_grid(gt: np.ndarray, recon: np.ndarray, max_clips: int = 4,
                    max_frames: int = 9) -> np.ndarray:
  """One RGB image of GT | reconstruction pairs.

  Args:
    gt, recon: [B, T, H, W, 3] uint8 clips of the same shape.
    max_clips: rows shown (the first clips).
    max_frames: frame pairs per row (evenly spaced over T, first and last included).

  Returns:
    [rows * (H + gap) - gap, cols * (2 W + gap) - gap, 3] uint8.
  """
  gt, recon = np.asarray(gt), np.asarray(recon)
  if gt.shape != recon.shape or gt.ndim != 5 or gt.shape[-1] != 3:
    raise ValueError(
      f"comparison_grid: gt {gt.shape} and recon {recon.shape} must both be [B, T, H, W, 3]"
    )
  if gt.dtype != np.uint8 or recon.dtype != np.uint8:
    raise ValueError(f"comparison_grid: expected uint8, got {gt.dtype} and {recon.dtype}")
  b, t, h, w, _ = gt.shape
  rows = min(b, max_clips)
  frames = np.unique(np.linspace(0, t - 1, min(t, max_frames)).round().astype(int))
  cols = len(frames)
  out = np.full((rows * (h + _GAP) - _GAP, cols * (2 * w + _GAP) - _GAP, 3), 255, np.uint8)
  for r in range(rows):
    for c, f in enumerate(frames):
      y, x = r * (h + _GAP), c * (2 * w + _GAP)
      out[y : y + h, x : x + w] = gt[r, f]
      out[y : y + h, x + w : x + 2 * w] = recon[r, f]
  return out


def write_png(path: str | os.PathLike, image: np.ndarray) -> str:
  """Writes an [H, W, 3] uint8 RGB image as PNG, atomically. Returns the path."""
  import cv2  # pylint: disable=import-outside-toplevel

  path = os.fspath(path)
  image = np.asarray(image)
  if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
    raise ValueError(f"write_png({path!r}): expected [H, W, 3] uint8, got {image.shape} {image.dtype}")
  ok, data = cv2.imencode(".png", image[..., ::-1])  # OpenCV wants BGR
  if not ok:
    raise OSError(f"write_png({path!r}): PNG encoding failed")

  def write(tmp):
    with open(tmp, "wb") as f:
      f.write(data.tobytes())

  return _write_via_temp(path, ".tmp", write)


def write_mp4(path: str | os.PathLike, gt: np.ndarray, recon: np.ndarray, fps: float = 10.0) -> str:
  """Writes clip 0 as an mp4 with GT on the left and the reconstruction on the right, atomically.

  Args:
    path: target ``.mp4`` path.
    gt, recon: [B, T, H, W, 3] (or [T, H, W, 3]) uint8.
    fps: frame rate.

  Raises:
    OSError: OpenCV has no working mp4 encoder here.
  """
  path = os.fspath(path)
  gt, recon = np.asarray(gt), np.asarray(recon)
  if gt.ndim == 5:
    gt, recon = gt[0], recon[0]
  if gt.shape != recon.shape or gt.ndim != 4 or gt.dtype != np.uint8 or recon.dtype != np.uint8:
    raise ValueError(
      f"write_mp4({path!r}): gt {gt.shape} {gt.dtype} and recon {recon.shape} {recon.dtype} must "
      "be [T, H, W, 3] uint8"
    )
  return write_video_mp4(path, np.concatenate([gt, recon], axis=2), fps)  # side by side along W


def _check_frames(fn: str, path: str, frames: np.ndarray) -> np.ndarray:
  frames = np.asarray(frames)
  if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
    raise ValueError(f"{fn}({path!r}): expected [T, H, W, 3] uint8 frames, got {frames.shape} "
                     f"{frames.dtype}")
  return frames


def write_video_mp4(path: str | os.PathLike, frames: np.ndarray, fps: float = 10.0) -> str:
  """Writes [T, H, W, 3] uint8 RGB frames as an mp4 (mp4v), atomically. Returns the path.

  Raises:
    OSError: OpenCV has no working mp4 encoder here.
  """
  import cv2  # pylint: disable=import-outside-toplevel

  path = os.fspath(path)
  frames = _check_frames("write_video_mp4", path, frames)
  _, h, w, _ = frames.shape

  def encode(tmp):
    writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
      raise OSError(f"write_mp4({path!r}): OpenCV could not open an mp4v writer")
    for f in frames:
      writer.write(np.ascontiguousarray(f[..., ::-1]))
    writer.release()
    if os.path.getsize(tmp) == 0:
      raise OSError(f"write_mp4({path!r}): OpenCV wrote an empty file")

  return _write_via_temp(path, ".mp4", encode)  # the container is chosen from the suffix


def _write_via_temp(path: str, suffix: str, write) -> str:
  """Runs ``write(tmp)`` on a temporary sibling with ``suffix`` (OpenCV picks the container from
  it), then commits it over ``path`` (``d4m_jax.data.atomic.atomic_path``)."""
  with atomic.atomic_path(path, suffix=suffix) as tmp:
    write(tmp)
  return path


def write_gif(path: str | os.PathLike, frames: np.ndarray, fps: float = 10.0) -> str:
  """Writes [T, H, W, 3] uint8 RGB frames as a looping GIF (OpenCV), atomically.

  Raises:
    OSError: OpenCV could not encode the animation.
  """
  import cv2  # pylint: disable=import-outside-toplevel

  path = os.fspath(path)
  frames = _check_frames("write_gif", path, frames)
  anim = cv2.Animation()
  anim.frames = [np.ascontiguousarray(f[..., ::-1]) for f in frames]  # OpenCV wants BGR
  anim.durations = [max(int(round(1000.0 / fps)), 10)] * len(frames)  # ms per frame
  anim.loop_count = 0  # forever

  def encode(tmp):
    if not cv2.imwriteanimation(tmp, anim) or os.path.getsize(tmp) == 0:
      raise OSError(f"write_gif({path!r}): OpenCV could not write the animation")

  return _write_via_temp(path, ".gif", encode)  # the format is chosen from the suffix


def write_json(path: str | os.PathLike, payload: Any) -> str:
  """Writes ``payload`` as indented JSON, atomically. Returns the path."""
  path = os.fspath(path)
  text = json.dumps(payload, indent=2, sort_keys=True) + "\n"

  def write(tmp):
    with open(tmp, "w") as f:
      f.write(text)

  return _write_via_temp(path, ".tmp", write)
