"""Automated spatial-referring metrics (EC, RSR, ISR, TCR) of generated robot videos.

The paper scores "pick the block of a specific colour and place it in the box" videos by hand
(appendix "Detailed definition of spatial referring abilities metrics"). Here each frame is
segmented by colour into robot, target block, distractor blocks and box, and the four metrics
become rules on the per-frame masks. The simulator makes this possible: the first frame of every
generated video is the real conditioning frame, whose exact segmentation the renderer gives, so a
per-class colour model is fitted on it (``ColourModel.fit``) and then labels every generated frame.
Without a segmentation the model is built from the known material colours (``from_colours``).

The rules (thresholds in ``ReferringThresholds``; distances are in units of the frame diagonal so
they do not depend on resolution):

- **EC** (embodiment consistency, 1-3 points per video). A frame's embodiment is *intact* when
  the robot is present, is one piece (its largest connected component holds at least
  ec_connected of its pixels: no fragments, no second arm) and still enters the image through
  the border it entered through in the first frame (the arm's base is outside the view), and its
  area stays within [1 / ec_area_factor, ec_area_factor] of the first frame's (an arm reaching
  towards the camera grows; one filling the frame is a distortion). Case I (3): every frame
  intact. Case II (2): changed but recognisable: present in every frame and intact in at least
  ec_loose_fraction of them. Case III (1): otherwise (it vanishes or is heavily distorted).
- **RSR** (referring success). The gripper point is the robot pixel closest to the target's
  first-frame position; d_t its distance to the target's centroid. Success when the gripper gets
  more than halfway, min_t d_t <= 0.5 d_0, and at that frame the target is closer to the gripper
  than every distractor (it went to the right colour, not past it to another block).
- **ISR** (interaction success). Fails on any of the paper's three conditions: (1) the target moves
  (centroid displacement > move_threshold) in a frame where the robot is not in contact (gripper
  distance > contact_threshold): it moved "unnaturally toward the gripper without physical
  contact"; (2) the gripper never reaches the target's first-frame position (distance always >
  contact_threshold); (3) the embodiment is heavily distorted (EC case III). Success additionally
  needs the target to have been moved by the robot (an untouched block is no interaction).
- **TCR** (task completion). The target is visible in the last frame and its centroid lies inside
  the box's bounding box in the last frame (image space, shrunk by box_margin), and it was not
  there in the first frame.

All functions are NumPy (videos are scored on the host after decoding).
"""

from __future__ import annotations

import dataclasses
from typing import Mapping, Sequence

import cv2
import numpy as np

BACKGROUND = 0
ROBOT = "robot"
TARGET = "target"
BOX = "box"


@dataclasses.dataclass(frozen=True)
class ReferringThresholds:
  """Rule thresholds; distances in fractions of the frame diagonal, areas in pixels."""

  min_area: int = 4  # fewer labelled pixels: the entity is absent in that frame
  ec_connected: float = 0.9
  ec_area_factor: float = 6.0
  ec_loose_fraction: float = 0.75
  contact_threshold: float = 0.04
  move_threshold: float = 0.03
  box_margin: float = 0.0


def colour_features(rgb: np.ndarray) -> np.ndarray:
  """[..., 3] RGB in [0, 1] -> [..., 3] (r / s, g / s, s / 3) with s = r + g + b.

  Chromaticity and brightness apart: diffuse shading scales a surface's RGB, which moves only the
  brightness coordinate, so that one can be given a wide tolerance and the chromaticity a tight one.
  """
  s = rgb.sum(-1, keepdims=True)
  chroma = rgb[..., :2] / np.maximum(s, 1e-3)
  return np.concatenate([chroma, s / 3.0], -1)


# Standard-deviation floors of the features (chromaticity r, g; brightness).
_FEATURE_STD_FLOOR = np.array([0.02, 0.02, 0.12])


class ColourModel:
  """Nearest-class-mean colour classifier with a per-class Mahalanobis rejection radius.

  Works on ``colour_features``. Classes: 0 background, then ``names`` in order. A pixel takes the
  class of the smallest Mahalanobis distance among the entity classes if that distance is below
  ``max_distance`` (about 3 standard deviations), else the background class: the background is
  too varied (table, floor, shadows) for one Gaussian, so it is "everything that is not an entity".
  """

  def __init__(self, names: Sequence[str], means: np.ndarray, inv_covs: np.ndarray,
               max_distance: float = 3.0):
    self.names = tuple(names)
    self.means = np.asarray(means, np.float64)  # [E, 3] colour_features
    self.inv_covs = np.asarray(inv_covs, np.float64)  # [E, 3, 3]
    if self.means.shape != (len(self.names), 3) or self.inv_covs.shape != (len(self.names), 3, 3):
      raise ValueError(f"ColourModel: means {self.means.shape} / inv_covs {self.inv_covs.shape} "
                       f"do not match {len(self.names)} classes")
    self.max_distance = float(max_distance)

  def label_of(self, name: str) -> int:
    if name not in self.names:
      raise KeyError(f"ColourModel has no class {name!r}; classes: {list(self.names)}")
    return 1 + self.names.index(name)

  @classmethod
  def from_colours(cls, colours: Mapping[str, Sequence[float]], spread: float = 1.5,
                   max_distance: float = 3.0) -> "ColourModel":
    """Classes around known material colours (RGB in [0, 1], as rendered under full light).

    Args:
      colours: class name -> RGB.
      spread: standard deviations in units of the feature floors (shading, anti-aliasing,
        codec noise).
    """
    names = list(colours)
    means = colour_features(np.asarray([colours[n][:3] for n in names], np.float64))
    inv = np.tile(np.diag(1.0 / (spread * _FEATURE_STD_FLOOR) ** 2), (len(names), 1, 1))
    return cls(names, means, inv, max_distance)

  @classmethod
  def fit(cls, frame: np.ndarray, labels: np.ndarray, names: Sequence[str],
          max_distance: float = 3.0) -> "ColourModel":
    """Per-class mean and covariance from a frame with known labels (the real first frame).

    Args:
      frame: [H, W, 3] uint8.
      labels: [H, W] int, 0 background, k in 1..E the class ``names[k - 1]``.
      names: E class names.

    Each class's feature standard deviations are floored (``_FEATURE_STD_FLOOR``) so a
    flat-coloured class still accepts the shading and noise of a generated frame.

    Raises:
      ValueError: shape mismatch, or a class without pixels (names it).
    """
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[-1] != 3 or labels.shape != frame.shape[:2]:
      raise ValueError(f"ColourModel.fit: frame {frame.shape} and labels {labels.shape} must be "
                       "[H, W, 3] and [H, W]")
    feats = colour_features(frame.reshape(-1, 3).astype(np.float64) / 255.0)
    flat = np.asarray(labels).reshape(-1)
    means, invs = [], []
    for k, name in enumerate(names, start=1):
      px = feats[flat == k]
      if len(px) < 2:
        raise ValueError(f"ColourModel.fit: class {name!r} (label {k}) has {len(px)} pixels in "
                         "the labelled frame; it must be visible to be modelled")
      cov = np.cov(px.T) + np.diag(_FEATURE_STD_FLOOR**2)
      means.append(px.mean(0))
      invs.append(np.linalg.inv(cov))
    return cls(names, np.stack(means), np.stack(invs), max_distance)

  def segment(self, frames: np.ndarray) -> np.ndarray:
    """Labels of [..., H, W, 3] uint8 frames -> [..., H, W] int32."""
    x = colour_features(np.asarray(frames, np.float64) / 255.0)[..., None, :] - self.means
    d2 = np.einsum("...ei,eij,...ej->...e", x, self.inv_covs, x)
    best = np.argmin(d2, axis=-1)
    ok = np.take_along_axis(d2, best[..., None], -1)[..., 0] <= self.max_distance**2
    return np.where(ok, best + 1, BACKGROUND).astype(np.int32)


@dataclasses.dataclass(frozen=True)
class Tracks:
  """Per-frame geometry of the entities, pixel coordinates (row, col).

  Attributes:
    area: class name -> [T] pixel counts.
    centroid: class name -> [T, 2] (NaN where absent).
    gripper: [T, 2] the robot pixel nearest the target's first-frame centroid (NaN if absent).
    box_bbox: [T, 4] (row0, col0, row1, col1) of the box pixels (NaN if absent).
    diagonal: frame diagonal in pixels.
    robot_connected: [T] fraction of the robot's pixels in its largest connected component.
    robot_borders: [T, 4] bool, the robot touches the top / bottom / left / right image border.
  """

  area: dict
  centroid: dict
  gripper: np.ndarray
  box_bbox: np.ndarray
  diagonal: float
  robot_connected: np.ndarray
  robot_borders: np.ndarray


def track(labels: np.ndarray, model: ColourModel, min_area: int = 4) -> Tracks:
  """Areas, centroids, gripper point and box extent per frame of a labelled video [T, H, W]."""
  t, h, w = labels.shape
  rows, cols = np.mgrid[0:h, 0:w]
  area, centroid = {}, {}
  for name in model.names:
    m = labels == model.label_of(name)
    a = m.sum((1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
      c = np.stack([(m * rows).sum((1, 2)) / a, (m * cols).sum((1, 2)) / a], -1)
    c[a < min_area] = np.nan
    area[name], centroid[name] = a, c
  anchor = centroid[TARGET][0]
  gripper = np.full((t, 2), np.nan)
  robot = labels == model.label_of(ROBOT)
  if np.all(np.isfinite(anchor)):
    dist = np.hypot(rows - anchor[0], cols - anchor[1])
    for i in range(t):
      if area[ROBOT][i] >= min_area:
        flat = np.where(robot[i], dist, np.inf).argmin()
        gripper[i] = (flat // w, flat % w)
  connected, borders = np.zeros(t), np.zeros((t, 4), bool)
  for i in range(t):
    m = robot[i].astype(np.uint8)
    if m.any():
      _, _, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
      connected[i] = stats[1:, cv2.CC_STAT_AREA].max() / m.sum()
      borders[i] = (m[0].any(), m[-1].any(), m[:, 0].any(), m[:, -1].any())
  box_bbox = np.full((t, 4), np.nan)
  if BOX in model.names:
    box = labels == model.label_of(BOX)
    for i in range(t):
      if area[BOX][i] >= min_area:
        r, c = np.nonzero(box[i])
        box_bbox[i] = (r.min(), c.min(), r.max(), c.max())
  return Tracks(area, centroid, gripper, box_bbox, float(np.hypot(h, w)), connected, borders)


def embodiment_case(tr: Tracks, th: ReferringThresholds = ReferringThresholds()) -> int:
  """EC points of one video: 3 (consistent), 2 (changed but recognisable), 1 (distorted)."""
  a = tr.area[ROBOT].astype(np.float64)
  if a[0] < th.min_area:
    return 1  # no robot even in the real first frame: nothing to be consistent with
  present = a >= th.min_area
  ratio = a / a[0]
  entry = tr.robot_borders[0]
  anchored = ~entry.any() | np.any(tr.robot_borders & entry, axis=1)
  intact = (present & (tr.robot_connected >= th.ec_connected) & anchored
            & (ratio <= th.ec_area_factor) & (ratio >= 1.0 / th.ec_area_factor))
  if intact.all():
    return 3
  return 2 if present.all() and intact.mean() >= th.ec_loose_fraction else 1


def _dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
  return np.hypot(a[..., 0] - b[..., 0], a[..., 1] - b[..., 1])


def referring_success(tr: Tracks, distractors: Sequence[str]) -> bool:
  """RSR: the gripper gets more than halfway to the target, and to it rather than a distractor."""
  d = _dist(tr.gripper, tr.centroid[TARGET])
  if not np.isfinite(d[0]) or not np.any(np.isfinite(d[1:])):
    return False
  t_star = int(np.nanargmin(np.where(np.arange(len(d)) == 0, np.nan, d)))
  if d[t_star] > 0.5 * d[0]:
    return False
  others = [_dist(tr.gripper[t_star], tr.centroid[n][t_star]) for n in distractors]
  return all(not np.isfinite(o) or d[t_star] < o for o in others)


def interaction_success(tr: Tracks, ec: int, th: ReferringThresholds = ReferringThresholds()
                        ) -> bool:
  """ISR: the robot reaches the target and moves it; the target never moves before contact."""
  if ec == 1:
    return False  # condition (3): the embodiment is too distorted to judge
  target = tr.centroid[TARGET]
  if not np.all(np.isfinite(target[0])):
    return False
  reach = _dist(tr.gripper, target[0]) / tr.diagonal  # to the target's first-frame position
  if not np.any(reach[1:] <= th.contact_threshold):
    return False  # condition (2): the gripper never reaches the target
  contact = _dist(tr.gripper, target) / tr.diagonal <= th.contact_threshold  # NaN -> False
  moved = _dist(target, target[0]) / tr.diagonal > th.move_threshold
  first_contact = int(np.argmax(contact)) if contact.any() else len(contact)
  if np.any(moved[:first_contact]):
    return False  # condition (1): it moved toward the gripper before any contact
  # Once touched, motion is the robot's doing (a carried block may drift from the gripper point
  # in the image through occlusion); an interaction must actually move the target.
  return bool(np.any(moved[first_contact:]))


def task_completed(tr: Tracks, th: ReferringThresholds = ReferringThresholds()) -> bool:
  """TCR: the target ends inside the box's image extent and did not start there."""

  def inside(i: int) -> bool:
    c, b = tr.centroid[TARGET][i], tr.box_bbox[i]
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(b))):
      return False
    m = th.box_margin * tr.diagonal
    return bool(b[0] + m <= c[0] <= b[2] - m and b[1] + m <= c[1] <= b[3] - m)

  return inside(len(tr.gripper) - 1) and not inside(0)


@dataclasses.dataclass(frozen=True)
class VideoScore:
  ec: int
  rsr: bool
  isr: bool
  tcr: bool


def score_video(video: np.ndarray, model: ColourModel, distractors: Sequence[str],
                th: ReferringThresholds = ReferringThresholds()) -> VideoScore:
  """The four metrics of one video [T, H, W, 3] uint8 (frame 0 the real conditioning frame).

  Raises:
    ValueError: a malformed video, or a model without the robot / target classes.
  """
  video = np.asarray(video)
  if video.ndim != 4 or video.shape[-1] != 3 or video.dtype != np.uint8:
    raise ValueError(f"score_video: video must be [T, H, W, 3] uint8, got {video.shape} "
                     f"{video.dtype}")
  for name in (ROBOT, TARGET, *distractors):
    model.label_of(name)
  tr = track(model.segment(video), model, th.min_area)
  ec = embodiment_case(tr, th)
  return VideoScore(ec=ec, rsr=referring_success(tr, distractors),
                    isr=interaction_success(tr, ec, th), tcr=task_completed(tr, th))


def aggregate(scores: Sequence[VideoScore]) -> dict[str, float]:
  """EC mean (1-3) and RSR / ISR / TCR rates over videos."""
  if not scores:
    raise ValueError("aggregate: no video scores")
  return {"EC": float(np.mean([s.ec for s in scores])),
          "RSR": float(np.mean([s.rsr for s in scores])),
          "ISR": float(np.mean([s.isr for s in scores])),
          "TCR": float(np.mean([s.tcr for s in scores])),
          "num_videos": len(scores)}
