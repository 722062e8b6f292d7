"""experiments.referring_metrics: the first frame's exact labels and the table."""

import mujoco
import numpy as np
import pytest

import mjx_envs
from d4m_jax.metrics import referring as ref
from experiments import referring_metrics
from mjx_envs.tasks import referring


def test_class_map_labels_every_entity_by_its_geoms():
  task = referring.tasks()[-1]  # a three-block scene
  spec = referring.referring_spec(task)
  m = mjx_envs.load(f"referring/{task}", render_cameras=()).mj_model
  names, label, distractors = referring_metrics.class_map(m, spec)
  assert names[:2] == [ref.ROBOT, ref.TARGET] and distractors == ["distractor_0", "distractor_1"]
  gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
  for g in spec["target"]["geoms"]:
    assert names[label[gid(g)] - 1] == ref.TARGET
  for d, name in zip(spec["distractors"], distractors):
    assert {names[label[gid(g)] - 1] for g in d["geoms"]} == {name}
  assert {names[label[gid(g)] - 1] for g in spec["box"]["geoms"]} == {ref.BOX}
  robot = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in referring.robot_bodies(m)}
  robot_geoms = [g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in robot]
  assert robot_geoms and all(names[label[g] - 1] == ref.ROBOT for g in robot_geoms)
  # Every class is a distinct label and the table / floor are classes of their own.
  assert sorted(set(label.tolist()) - {0}) == list(range(1, len(names) + 1))


def test_table_and_unknown_models():
  summary = {"2 blocks": {"expert": {"EC": 3.0, "RSR": 1.0, "ISR": 0.5, "TCR": 0.5,
                                     "num_videos": 2}}}
  row = referring_metrics.format_table(summary).splitlines()[2].split()
  assert row == ["2", "blocks", "expert", "3.00", "100.0%", "50.0%", "50.0%", "2"]
  with pytest.raises(ValueError, match="unknown models"):
    referring_metrics.run(referring_metrics.parse_args(["--models", "dreamer"]))
