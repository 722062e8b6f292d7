"""`python -m experiments.collect` end to end on a real task with both cameras rendered.

A random policy with `--keep_failed` stands in for the expert (it never succeeds in 3 steps), so
the run stores failed episodes whose contents are still fully checkable. Compile budget: one
batched reset and one rollout loop (B=2, cameras on) are compiled; the resumed runs build
programs with the same HLO, which XLA's persistent cache (tests/conftest.py) serves.
"""

import os

import h5py
import numpy as np
import pytest

from experiments import collect
from mjx_envs.data import DatasetFileError
from mjx_envs.tasks import SUITES, init_states

SUITE = "libero_spatial"
TASK = SUITES[SUITE].tasks[1]
NQ, NV = 48, 43  # LIBERO-Spatial's qpos / qvel sizes (libero.md section 1.1)
STEPS, NOOP, CTRL_DT = 3, 10, 0.05


def _argv(out, episodes, *extra):
  return ["--suite", SUITE, "--tasks", "1", "--episodes", str(episodes), "--out", str(out),
          "--policy", "random", "--keep_failed", "--batch_size", "2",
          "--max_steps", str(STEPS), *extra]


@pytest.mark.slow
def test_collect_writes_reads_back_and_resumes(tmp_path, capsys):
  summaries = collect.run(collect.parse_args(_argv(tmp_path, 2)))
  path = os.path.join(tmp_path, SUITE, f"{TASK}_demo.hdf5")
  assert [s.path for s in summaries] == [path]
  assert summaries[0].episodes == 2 and summaries[0].frames == 2 * STEPS
  printed = capsys.readouterr().out
  assert TASK[:40] in printed and "0/2" in printed  # the summary table: 0 of 2 succeeded

  rows = init_states.load(init_states.path_for(SUITE, TASK), NQ + 7 * 2)
  with h5py.File(path, "r") as f:
    data = f["data"]
    assert data.attrs["num_demos"] == 2 and data.attrs["total"] == 2 * STEPS
    assert data.attrs["suite"] == SUITE and data.attrs["task_name"] == TASK
    assert data.attrs["task_id"] == 1 and data.attrs["macros_image_convention"] == "opencv"
    assert data.attrs["language"] == TASK.replace("_", " ")
    assert data.attrs["bddl_language"].startswith("Pick the akita black bowl")
    assert "(:goal" in data.attrs["bddl_file_content"]
    assert data["model_mjb"].dtype == np.uint8 and data["model_mjb"].size > 1000
    for k in range(2):
      d = data[f"demo_{k}"]
      assert d.attrs["init_index"] == k and d.attrs["attempt"] == k
      assert d.attrs["num_samples"] == STEPS and not d.attrs["success"]
      for cam in ("agentview_rgb", "eye_in_hand_rgb"):
        img = d[f"obs/{cam}"][:]
        assert img.shape == (STEPS, 128, 128, 3) and img.dtype == np.uint8
        assert img.std() > 10  # a rendered scene, not a blank buffer
        assert d[f"final_obs/{cam}"].shape == (1, 128, 128, 3)
      states, actions = d["states"][:], d["actions"][:]
      assert states.shape == (STEPS, 1 + NQ + NV) and actions.shape == (STEPS, 7)
      assert np.all(np.abs(actions) <= 1.0)
      # The 10 settle steps ran before the first recorded step and are not recorded:
      # sim time starts at 10 x 50 ms and advances one control period per step
      # (float32 sim time: 1e-5 s covers its rounding after 325 substeps).
      np.testing.assert_allclose(states[:, 0], (NOOP + np.arange(STEPS)) * CTRL_DT, atol=1e-5)
      # Proprio views agree with each other and with the sim state.
      np.testing.assert_allclose(d["obs/joint_states"][:], states[:, 1:8], atol=1e-6)
      np.testing.assert_allclose(d["obs/gripper_states"][:], states[:, 8:10], atol=1e-6)
      robot = d["robot_states"][:]
      np.testing.assert_array_equal(robot[:, :2], d["obs/gripper_states"][:])
      np.testing.assert_array_equal(robot[:, 2:5], d["obs/ee_pos"][:])
      np.testing.assert_array_equal(d["obs/ee_states"][:, :3], d["obs/ee_pos"][:])
      assert np.allclose(np.linalg.norm(robot[:, 5:9], axis=1), 1.0, atol=1e-5)  # unit quats
      # Demo k started from shipped init state k (qpos + fixture poses).
      np.testing.assert_array_equal(d.attrs["init_row"], rows[k])
      np.testing.assert_array_equal(d.attrs["init_state"][1:1 + NQ], rows[k, :NQ])

  # Re-running with a larger target appends one episode (attempt 2), never repeating 0 or 1.
  before = os.path.getmtime(path)
  collect.run(collect.parse_args(_argv(tmp_path, 3)))
  with h5py.File(path, "r") as f:
    assert f["data"].attrs["num_demos"] == 3 and f["data"].attrs["next_attempt"] == 3
    assert [f[f"data/demo_{k}"].attrs["attempt"] for k in range(3)] == [0, 1, 2]
  assert os.path.getmtime(path) >= before
  # Running again with the target met changes nothing.
  size = os.path.getsize(path)
  summaries = collect.run(collect.parse_args(_argv(tmp_path, 3)))
  assert summaries[0].new_episodes == 0 and summaries[0].attempts == 0
  assert os.path.getsize(path) == size
  # Other settings on the same directory are refused, naming the attribute.
  with pytest.raises(DatasetFileError, match="'seed' is 0 but this run has 5"):
    collect.run(collect.parse_args(_argv(tmp_path, 4, "--seed", "5")))
  assert sorted(os.listdir(os.path.join(tmp_path, SUITE))) == [
    "collect_summary.json", f"{TASK}_demo.hdf5"]  # no temporaries left


def test_collect_rejects_bad_flags():
  with pytest.raises(SystemExit):
    collect.parse_args(["--suite", SUITE, "--episodes", "2", "--out", "x", "--batch_size", "256"])
  with pytest.raises(SystemExit):
    collect.parse_args(["--suite", SUITE, "--episodes", "0", "--out", "x"])
