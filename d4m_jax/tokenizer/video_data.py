"""Video clips for tokenizer training: LIBERO-layout HDF5 episodes, or a synthetic source.

``EpisodeVideoClips`` reads ``/data/demo_<k>/obs/<image_key>`` ([T, H, W, 3] uint8) from the
``*_demo.hdf5`` files that ``python -m experiments.collect`` writes (``docs/dataset_format.md``)
or from LIBERO's original files, which share the layout. Images stored bottom-row first
(``/data`` attr ``macros_image_convention == "opengl"``) are flipped upright. Clips of
``1 + 4k`` frames (optionally every ``frame_stride``-th frame) are sampled uniformly over all
valid start positions, resized with area interpolation if a size is given, and optionally
randomly cropped: the VAE is fully convolutional, so it can train on crops (cheap) and encode
full frames.

Both sources have a deterministic ``batch(step) -> {"video": [B, T, H, W, 3] uint8}`` (a pure
function of seed and step), the dataset protocol of ``d4m_jax.training.trainer``.
"""

from __future__ import annotations

import dataclasses
import os
import re
import numpy as np

from d4m_jax.data import frames as frames_lib
from d4m_jax.data.episodes import find_demo_files  # HDF5 discovery, shared with the reader

_DEMO = re.compile(r"^demo_(\d+)$")


def random_crops(video: np.ndarray, crop: int | None, rng: np.random.Generator) -> np.ndarray:
  """One uniformly placed ``crop x crop`` window per clip of [B, T, H, W, C] (None: no crop).

  Raises:
    ValueError: the crop is larger than the frames.
  """
  if not crop:
    return video
  b, _, h, w, _ = video.shape
  if crop > h or crop > w:
    raise ValueError(f"random_crops: crop {crop} larger than the frames (H, W) = {(h, w)}")
  ys = rng.integers(0, h - crop + 1, size=b)
  xs = rng.integers(0, w - crop + 1, size=b)
  return np.stack([v[:, y : y + crop, x : x + crop] for v, y, x in zip(video, ys, xs)])


class EpisodeVideoClips:
  """Random fixed-length clips from the camera streams of HDF5 episode files.

  Holding out the last ``holdout_demos`` demos of each file gives a disjoint ``"eval"`` split.
  File handles stay open for the dataset's lifetime; call ``close()`` when done.
  """

  def __init__(
    self,
    path: str | os.PathLike,
    *,
    batch_size: int,
    frames: int,
    size: tuple[int, int] | None = None,
    frame_stride: int = 1,
    crop: int | None = None,
    image_key: str = "agentview_rgb",
    split: str = "all",
    holdout_demos: int = 0,
    seed: int = 0,
  ):
    """Indexes the episodes.

    Args:
      path: an HDF5 file or a directory searched recursively for ``*_demo.hdf5``.
      batch_size: clips per batch B.
      frames: clip length T (``1 + 4k`` for the VAE).
      size: (H, W) to resize to, or None to keep the stored size.
      frame_stride: take every n-th stored frame (more motion per clip).
      crop: side of a random square crop per clip, after resizing (None: whole frames).
      image_key: the camera under ``obs/`` (``agentview_rgb`` or ``eye_in_hand_rgb``).
      split: ``"all"``, ``"train"`` (all but the held-out demos) or ``"eval"`` (only those).
      holdout_demos: demos per file reserved for ``"eval"`` (the highest-numbered ones).
      seed: sampling seed.

    Raises:
      FileNotFoundError: no files.
      ValueError: a file lacks ``/data`` or the image key, has images that are not
        [T, H, W, 3] uint8, an unknown image convention, or no demo is long enough.
    """
    import h5py  # pylint: disable=import-outside-toplevel

    if split not in ("all", "train", "eval"):
      raise ValueError(f"EpisodeVideoClips: split {split!r} not in ('all', 'train', 'eval')")
    if batch_size < 1 or frames < 1 or frame_stride < 1:
      raise ValueError(
        f"EpisodeVideoClips: batch_size, frames and frame_stride must be >= 1, got "
        f"{batch_size}, {frames}, {frame_stride}"
      )
    self.batch_size, self.frames, self.size = batch_size, frames, size
    self.frame_stride, self.crop, self.seed = frame_stride, crop, seed
    self._span = (frames - 1) * frame_stride + 1  # stored frames one clip covers
    self._files = [h5py.File(f, "r") for f in find_demo_files(path)]
    self._clips: list[tuple[int, str, bool]] = []  # (file index, dataset path, flip)
    starts = []
    shape = None
    for i, f in enumerate(self._files):
      name = f.filename
      if "data" not in f:
        raise ValueError(f"{name}: no /data group; not a LIBERO-layout episode file")
      convention = f["data"].attrs.get("macros_image_convention", None)
      if isinstance(convention, bytes):
        convention = convention.decode()
      if convention not in ("opencv", "opengl"):
        raise ValueError(
          f"{name}: /data attr 'macros_image_convention' is {convention!r}, expected 'opencv' "
          "(upright) or 'opengl' (bottom row first)"
        )
      demos = sorted((k for k in f["data"] if _DEMO.match(k)), key=lambda k: int(k[5:]))
      if split == "train":
        demos = demos[: max(len(demos) - holdout_demos, 0)]
      elif split == "eval":
        demos = demos[len(demos) - holdout_demos :] if holdout_demos else []
      for demo in demos:
        key = f"data/{demo}/obs/{image_key}"
        if key not in f:
          raise ValueError(f"{name}: missing dataset /{key}")
        ds = f[key]
        if ds.ndim != 4 or ds.shape[-1] != 3 or ds.dtype != np.uint8:
          raise ValueError(
            f"{name}: /{key} has shape {ds.shape} dtype {ds.dtype}, expected [T, H, W, 3] uint8"
          )
        if shape is not None and ds.shape[1:3] != shape and size is None:
          raise ValueError(
            f"{name}: /{key} frames are {ds.shape[1:3]}, earlier files {shape}; pass size=(H, W)"
          )
        shape = ds.shape[1:3]
        if ds.shape[0] >= self._span:
          self._clips.append((i, key, convention == "opengl"))
          starts.append(ds.shape[0] - self._span + 1)
    if not self._clips:
      raise ValueError(
        f"EpisodeVideoClips({os.fspath(path)!r}, split={split!r}): no demo has >= {self._span} "
        f"frames of obs/{image_key} (frames={frames}, frame_stride={frame_stride})"
      )
    self._starts = np.asarray(starts, np.int64)
    self._cum = np.cumsum(self._starts)
    self.frame_size = tuple(size) if size is not None else tuple(int(s) for s in shape)
    if crop and crop > min(self.frame_size):
      raise ValueError(f"EpisodeVideoClips: crop {crop} larger than the frames {self.frame_size}")

  @property
  def num_demos(self) -> int:
    """Demos long enough for one clip."""
    return len(self._clips)

  @property
  def num_clips(self) -> int:
    """Distinct clip start positions over all demos."""
    return int(self._cum[-1])

  def clip(self, index: int) -> np.ndarray:
    """The ``index``-th clip in [0, num_clips) (demo-major order), [T, H, W, 3] uint8."""
    d = int(np.searchsorted(self._cum, index, side="right"))
    start = index - (int(self._cum[d - 1]) if d else 0)
    fi, key, flip = self._clips[d]
    x = self._files[fi][key][start : start + self._span : self.frame_stride]
    if flip:
      x = x[:, ::-1]
    if self.size is not None:
      x = frames_lib.resize_area(x, self.size)
    return np.ascontiguousarray(x)

  def batch(self, step: int, crop: bool = True) -> dict[str, np.ndarray]:
    """``{"video": [B, T, H, W, 3] uint8}``, clips drawn uniformly (seeded by seed, step).

    ``crop=False`` returns the same clips as whole frames (e.g. to measure latent statistics
    on what the tokenizer will encode, not on training crops).
    """
    rng = np.random.default_rng([self.seed, int(step)])
    idx = rng.integers(0, self.num_clips, size=self.batch_size)
    video = np.stack([self.clip(int(i)) for i in idx])
    return {"video": random_crops(video, self.crop if crop else None, rng)}

  def close(self) -> None:
    for f in self._files:
      f.close()
    self._files = []


@dataclasses.dataclass(frozen=True)
class SyntheticVideos:
  """Moving, coloured rectangles and discs over a smooth gradient, as uint8 video clips.

  Every clip has a random background gradient and ``num_shapes`` shapes, each with its own
  colour, size and constant velocity (wrapping around), so frames are temporally coherent and
  the data has edges, flat regions and motion, like rendered robot scenes.

  Attributes:
    batch_size: clips per batch B.
    frames: clip length T.
    height: H.
    width: W.
    num_shapes: shapes per clip.
    crop: side of a random square crop per clip (0: whole frames).
    seed: dataset seed.
  """

  batch_size: int = 4
  frames: int = 9
  height: int = 32
  width: int = 32
  num_shapes: int = 3
  crop: int = 0
  seed: int = 0

  def batch(self, step: int, crop: bool = True) -> dict[str, np.ndarray]:
    """``{"video": [B, T, H, W, 3] uint8}`` for ``step`` (deterministic); ``crop=False``: the
    same clips as whole frames."""
    rng = np.random.default_rng([self.seed, 1, int(step)])
    b, t, h, w, k = self.batch_size, self.frames, self.height, self.width, self.num_shapes
    ys, xs = np.meshgrid(np.linspace(0, 1, h), np.linspace(0, 1, w), indexing="ij")
    c0, c1 = rng.uniform(0, 255, (2, b, 3))
    angle = rng.uniform(0, 2 * np.pi, b)
    ramp = (np.cos(angle)[:, None, None] * ys + np.sin(angle)[:, None, None] * xs + 1.4) / 2.8
    bg = c0[:, None, None] + (c1 - c0)[:, None, None] * ramp[..., None]  # [B, H, W, 3]
    video = np.repeat(bg[:, None], t, axis=1)
    pos = rng.uniform(0, 1, (b, k, 2))
    vel = rng.uniform(-0.06, 0.06, (b, k, 2))
    half = rng.uniform(0.08, 0.2, (b, k, 2))
    colour = rng.uniform(0, 255, (b, k, 3))
    disc = rng.random((b, k)) < 0.5
    for i in range(t):
      c = (pos + i * vel) % 1.0  # [B, K, 2]
      # Wrapped distances to each shape's centre in units of its half-size, [B, K, H, W].
      dy = np.abs((ys[None, None] - c[..., 0, None, None] + 0.5) % 1.0 - 0.5)
      dx = np.abs((xs[None, None] - c[..., 1, None, None] + 0.5) % 1.0 - 0.5)
      dy, dx = dy / half[..., 0, None, None], dx / half[..., 1, None, None]
      inside = np.where(disc[..., None, None], dy**2 + dx**2 <= 1.0, np.maximum(dy, dx) <= 1.0)
      for j in range(k):  # later shapes cover earlier ones
        m = inside[:, j, :, :, None]
        video[:, i] = np.where(m, colour[:, j, None, None], video[:, i])
    video = np.clip(np.round(video), 0, 255).astype(np.uint8)
    return {"video": random_crops(video, self.crop if crop else None, rng)}

