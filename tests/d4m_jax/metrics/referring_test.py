"""Spatial-referring metrics on synthetic videos whose outcome is known by construction."""

import numpy as np
import pytest

from d4m_jax.metrics import referring as ref

H = W = 64
COLOURS = {"robot": (0.95, 0.95, 0.95), "target": (0.9, 0.1, 0.1), "blue": (0.1, 0.2, 0.9),
           "box": (0.3, 0.8, 0.3)}
TABLE = (0.70, 0.55, 0.40)


def _disc(img, lab, centre, radius, rgb, label):
  r, c = np.mgrid[0:H, 0:W]
  m = np.hypot(r - centre[0], c - centre[1]) <= radius
  img[m] = np.asarray(rgb) * 255
  lab[m] = label


def _video(robot_path, target_path, blue=(40, 50), robot_radius=None, shade=1.0, arm=None,
           ghost=()):
  """Frames with the box drawn first (the block sits on top of it), then blocks, then the robot:
  a gripper disc hanging from an arm that enters through the top border (``arm[t]`` False: a
  floating gripper); frames in ``ghost`` get a second, detached robot blob."""
  frames, labels = [], []
  for t, (rc, tc) in enumerate(zip(robot_path, target_path)):
    img = np.empty((H, W, 3)); img[:] = np.asarray(TABLE) * 255
    lab = np.zeros((H, W), np.int32)
    img[8:24, 40:60] = np.asarray(COLOURS["box"]) * 255; lab[8:24, 40:60] = 4
    _disc(img, lab, blue, 3, COLOURS["blue"], 3)
    if tc is not None:
      _disc(img, lab, tc, 3, COLOURS["target"], 2)
    radius = 4 if robot_radius is None else robot_radius[t]
    if rc is not None and radius > 0:
      _disc(img, lab, rc, radius, COLOURS["robot"], 1)
      if arm is None or arm[t]:
        c0 = int(round(rc[1]))
        img[: int(round(rc[0])), c0 - 1:c0 + 1] = np.asarray(COLOURS["robot"]) * 255
        lab[: int(round(rc[0])), c0 - 1:c0 + 1] = 1
    if t in ghost:
      _disc(img, lab, (56, 56), 4, COLOURS["robot"], 1)
    frames.append(np.clip(img * shade, 0, 255).astype(np.uint8)); labels.append(lab)
  return np.stack(frames), np.stack(labels)


def _lerp(a, b, n):
  return [tuple(np.asarray(a) + (np.asarray(b) - a) * i / (n - 1)) for i in range(n)]


TARGET0, BOX = (45, 15), (16, 50)


def _pick_and_place():
  # The robot approaches from above the target (offset 5 px), then carries it to the box.
  approach = _lerp((10, 10), (TARGET0[0] - 5, TARGET0[1]), 8)
  carry = _lerp((TARGET0[0] - 5, TARGET0[1]), (BOX[0] - 5, BOX[1]), 8)
  robot = approach + carry
  target = [TARGET0] * 8 + [(r + 5, c) for r, c in carry]
  return robot, target


def _model():
  return ref.ColourModel.from_colours({k: COLOURS[k] for k in ("robot", "target", "blue", "box")})


def test_successful_pick_and_place_scores_everything():
  video, labels = _video(*_pick_and_place())
  s = ref.score_video(video, _model(), ["blue"])
  assert s == ref.VideoScore(ec=3, rsr=True, isr=True, tcr=True)
  # The model fitted on the labelled first frame labels the video the same way.
  fitted = ref.ColourModel.fit(video[0], labels[0], ["robot", "target", "blue", "box"])
  assert ref.score_video(video, fitted, ["blue"]) == s
  # Uniform shading (a 20% darker render) leaves the segmentation and the answer unchanged.
  dark, _ = _video(*_pick_and_place(), shade=0.8)
  for model in (fitted, _model()):
    assert np.mean(model.segment(dark) == labels) == 1.0  # table stays background, no confusions
    assert ref.score_video(dark, model, ["blue"]) == s


def test_going_to_the_distractor_fails_referring_and_interaction():
  robot = _lerp((10, 10), (40 - 5, 50), 16)  # to the blue block instead
  video, _ = _video(robot, [TARGET0] * 16)
  s = ref.score_video(video, _model(), ["blue"])
  assert (s.rsr, s.isr, s.tcr) == (False, False, False) and s.ec == 3


def test_target_moving_without_contact_fails_interaction_only():
  robot, _ = _pick_and_place()
  target = [TARGET0] * 4 + _lerp((TARGET0[0] - 2, TARGET0[1]), (BOX[0], BOX[1]), 12)
  video, _ = _video(robot, target)  # the block slides off before the robot arrives
  s = ref.score_video(video, _model(), ["blue"])
  assert s.isr is False and s.tcr is True


def test_embodiment_cases():
  robot, target = _pick_and_place()
  n = len(robot)
  # The arm reaching down grows the robot's area: that is consistent, not a distortion.
  assert ref.score_video(_video(robot, target)[0], _model(), ["blue"]).ec == 3
  # A detached second blob in 2 of 16 frames: changed but recognisable.
  video, _ = _video(robot, target, ghost=(5, 9))
  assert ref.score_video(video, _model(), ["blue"]).ec == 2
  # A gripper floating free of its arm from frame 4 on: heavily distorted.
  video, _ = _video(robot, target, arm=[True] * 4 + [False] * (n - 4))
  assert ref.score_video(video, _model(), ["blue"]).ec == 1
  video, _ = _video(robot, target, robot_radius=[4] * 4 + [0] * (n - 4))
  s = ref.score_video(video, _model(), ["blue"])
  assert s.ec == 1 and s.isr is False  # the robot vanishes


def test_never_reaching_fails_and_aggregate():
  video, _ = _video(_lerp((10, 10), (20, 20), 10), [TARGET0] * 10)
  s = ref.score_video(video, _model(), ["blue"])
  assert (s.rsr, s.isr, s.tcr) == (False, False, False)
  good = ref.score_video(_video(*_pick_and_place())[0], _model(), ["blue"])
  agg = ref.aggregate([s, good])
  assert agg == {"EC": 3.0, "RSR": 0.5, "ISR": 0.5, "TCR": 0.5, "num_videos": 2}


def test_bad_input_errors():
  with pytest.raises(ValueError, match=r"\[T, H, W, 3\] uint8"):
    ref.score_video(np.zeros((4, 8, 8, 3), np.float32), _model(), ["blue"])
  with pytest.raises(KeyError, match="no class 'yellow'"):
    ref.score_video(np.zeros((4, 8, 8, 3), np.uint8), _model(), ["yellow"])
  with pytest.raises(ValueError, match="class 'box' .* has 0 pixels"):
    ref.ColourModel.fit(np.zeros((8, 8, 3), np.uint8), np.zeros((8, 8), int), ["box"])
