"""Resizing stored frames (host NumPy, OpenCV).

Every pipeline that feeds frames of another size to a model (tokenizer training, pretokenize, the
action model's datasets) shrinks them the same way: area interpolation, the box average of an
integer down-scale, which keeps thin structures such as the gripper instead of aliasing them.
"""

from __future__ import annotations

import numpy as np


def resize_area(frames: np.ndarray, size: tuple[int, int]) -> np.ndarray:
  """[T, H, W, 3] uint8 -> [T, h, w, 3] with ``cv2.INTER_AREA``; ``frames`` itself at that size.

  Args:
    frames: the frames.
    size: (h, w).
  """
  h, w = (int(s) for s in size)
  if tuple(frames.shape[1:3]) == (h, w):
    return frames
  import cv2  # pylint: disable=import-outside-toplevel

  return np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in frames])
