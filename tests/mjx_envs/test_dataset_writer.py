"""LIBERO-layout HDF5 writer: layout, appends, atomicity under a crash, resume checks.

Episodes here are synthetic arrays (no physics), so every value read back is known exactly.
"""

import glob
import os

import h5py
import numpy as np
import pytest

from mjx_envs.data import libero_hdf5 as fmt

NQ, NV, H = 4, 3, 8
ATTRS = {"format": fmt.FORMAT, "format_version": fmt.FORMAT_VERSION, "suite": "toy",
         "task_name": "stack", "policy": "expert", "seed": 0, "image_size": H,
         "macros_image_convention": "opencv", "max_steps": 20, "num_noop": 10,
         "action_noise": 0.0, "keep_failed": False, "language": "stack the blocks"}


def episode(t, value, success=True):
  rng = np.random.default_rng(value)
  obs = {"agentview_rgb": np.full((t, H, H, 3), value, np.uint8),
         "eye_in_hand_rgb": rng.integers(0, 255, (t, H, H, 3), dtype=np.uint8),
         "joint_states": rng.normal(size=(t, 7)), "gripper_states": rng.normal(size=(t, 2)),
         "ee_pos": rng.normal(size=(t, 3)), "ee_ori": rng.normal(size=(t, 3)),
         "ee_states": rng.normal(size=(t, 6))}
  return fmt.Episode(
    actions=rng.uniform(-1, 1, (t, 7)).astype(np.float32),
    states=rng.normal(size=(t, 1 + NQ + NV)), robot_states=rng.normal(size=(t, 9)),
    obs=obs, final_obs={k: v[-1:] for k, v in obs.items()},
    gripper_accum=rng.uniform(-1, 1, (t, 2)), success=success,
    attrs={"init_index": value, "attempt": value, "init_row": np.arange(NQ, dtype=np.float64)})


def progress(next_attempt):
  return {"next_attempt": next_attempt, "attempts": next_attempt, "attempt_successes": 1}


def test_layout_shapes_dtypes_and_attrs(tmp_path):
  path = fmt.demo_file_path(str(tmp_path), "toy", "stack")
  assert path.endswith(os.path.join("toy", "stack_demo.hdf5"))
  eps = [episode(5, 1), episode(3, 2, success=False)]
  fmt.append_demos(path, eps, ATTRS, progress(2), model_mjb=b"\x01\x02\x03")
  with h5py.File(path, "r") as f:
    data = f["data"]
    assert data.attrs["num_demos"] == 2 and data.attrs["total"] == 8
    assert data.attrs["language"] == "stack the blocks" and data.attrs["next_attempt"] == 2
    np.testing.assert_array_equal(data["model_mjb"][:], [1, 2, 3])
    d0 = data["demo_0"]
    assert d0.attrs["num_samples"] == 5 and bool(d0.attrs["success"])
    assert d0.attrs["init_index"] == 1
    np.testing.assert_array_equal(d0.attrs["init_row"], np.arange(NQ))
    assert d0["obs/agentview_rgb"].shape == (5, H, H, 3)
    assert d0["obs/agentview_rgb"].dtype == np.uint8
    assert d0["obs/agentview_rgb"].compression == "gzip"
    assert d0["obs/agentview_rgb"].chunks == (1, H, H, 3)  # one frame per chunk
    np.testing.assert_array_equal(d0["obs/eye_in_hand_rgb"][:], eps[0].obs["eye_in_hand_rgb"])
    assert d0["states"].shape == (5, 1 + NQ + NV) and d0["states"].dtype == np.float64
    # Actions are stored as float64, like LIBERO; the float32 values survive exactly.
    np.testing.assert_array_equal(d0["actions"][:], eps[0].actions)
    assert d0["robot_states"].shape == (5, 9) and d0["gripper_accum"].shape == (5, 2)
    assert d0["final_obs/agentview_rgb"].shape == (1, H, H, 3)
    np.testing.assert_array_equal(d0["rewards"][:], [0, 0, 0, 0, 1])
    np.testing.assert_array_equal(d0["dones"][:], [0, 0, 0, 0, 1])
    assert d0["rewards"].dtype == np.uint8
    # A failed episode (kept with keep_failed) never gets the terminal reward.
    np.testing.assert_array_equal(data["demo_1/rewards"][:], [0, 0, 0])
    assert not bool(data["demo_1"].attrs["success"])


def test_appends_continue_the_numbering_and_update_progress(tmp_path):
  path = str(tmp_path / "toy" / "stack_demo.hdf5")
  fmt.append_demos(path, [episode(4, 1)], ATTRS, progress(1))
  fmt.append_demos(path, [episode(2, 2), episode(6, 3)], ATTRS, progress(5))
  assert fmt.read_progress(path, ATTRS) == {"num_demos": 3, "total": 12, "next_attempt": 5,
                                            "attempts": 5, "attempt_successes": 1}
  with h5py.File(path, "r") as f:
    assert sorted(f["data"]) == ["demo_0", "demo_1", "demo_2"]
    assert f["data/demo_2"].attrs["attempt"] == 3
    assert f["data/demo_0/obs/agentview_rgb"][0, 0, 0, 0] == 1  # old demos untouched
  # No episodes: only the attempt counter moves (a chunk where every attempt failed).
  fmt.append_demos(path, [], ATTRS, progress(9))
  assert fmt.read_progress(path)["next_attempt"] == 9 and fmt.read_progress(path)["num_demos"] == 3


def test_a_crash_while_appending_leaves_the_old_file_and_no_partial_one(tmp_path, monkeypatch):
  path = str(tmp_path / "toy" / "stack_demo.hdf5")
  fmt.append_demos(path, [episode(4, 1)], ATTRS, progress(1))
  before = open(path, "rb").read()
  real = fmt._write_demo
  calls = []

  def crash_on_second(*args, **kwargs):
    calls.append(1)
    if len(calls) == 2:
      raise KeyboardInterrupt("simulated kill in the middle of an append")
    return real(*args, **kwargs)

  monkeypatch.setattr(fmt, "_write_demo", crash_on_second)
  with pytest.raises(KeyboardInterrupt):
    fmt.append_demos(path, [episode(4, 2), episode(4, 3)], ATTRS, progress(3))
  assert open(path, "rb").read() == before  # byte for byte
  assert sorted(os.listdir(tmp_path / "toy")) == ["stack_demo.hdf5"]
  # Same for a first write: nothing at the final path, no temporary.
  new = str(tmp_path / "toy" / "other_demo.hdf5")
  calls.clear()
  with pytest.raises(KeyboardInterrupt):
    fmt.append_demos(new, [episode(4, 2), episode(4, 3)], ATTRS, progress(2))
  assert sorted(os.listdir(tmp_path / "toy")) == ["stack_demo.hdf5"]


def test_stale_temporaries_of_a_killed_run_are_hidden_and_removed(tmp_path):
  path = str(tmp_path / "toy" / "stack_demo.hdf5")
  fmt.append_demos(path, [episode(4, 1)], ATTRS, progress(1))
  # What SIGKILL during an append leaves behind: the hidden temporary sibling.
  stale = tmp_path / "toy" / ".stack_demo.hdf5.abc123.tmp"
  stale.write_bytes(b"half written")
  assert glob.glob(str(tmp_path / "toy" / "*_demo.hdf5")) == [path]  # readers never see it
  assert fmt.remove_stale_temporaries(path) == [str(stale)]
  assert not stale.exists() and os.path.exists(path)


def test_resume_refuses_other_settings_and_foreign_files(tmp_path):
  path = str(tmp_path / "toy" / "stack_demo.hdf5")
  assert fmt.read_progress(path)["num_demos"] == 0  # no file yet
  fmt.append_demos(path, [episode(4, 1)], ATTRS, progress(1))
  with pytest.raises(fmt.DatasetFileError, match=r"'seed' is 0 but this run has 3"):
    fmt.append_demos(path, [episode(4, 2)], {**ATTRS, "seed": 3}, progress(2))
  assert fmt.read_progress(path)["num_demos"] == 1
  foreign = str(tmp_path / "libero_demo.hdf5")
  with h5py.File(foreign, "w") as f:
    f.create_group("data").attrs["env_name"] = "Libero_Tabletop_Manipulation"
  with pytest.raises(fmt.DatasetFileError, match="refusing to append"):
    fmt.read_progress(foreign)
  garbage = tmp_path / "garbage_demo.hdf5"
  garbage.write_bytes(b"not hdf5")
  with pytest.raises(fmt.DatasetFileError, match=str(garbage)):
    fmt.read_progress(str(garbage))
  with pytest.raises(ValueError, match="compression must be one of"):
    fmt.append_demos(path, [], ATTRS, progress(1), compression="zstd")


def test_quat_to_axis_angle_matches_known_rotations():
  s = np.sqrt(0.5)
  q = np.array([[0, 0, 0, 1.0], [0, 0, s, s], [1.0, 0, 0, 0], [0, -s, 0, s]])
  expected = np.array([[0, 0, 0], [0, 0, np.pi / 2], [np.pi, 0, 0], [0, -np.pi / 2, 0]])
  # float64 round trip through arccos: 1e-7 covers its error near w = +-1.
  np.testing.assert_allclose(fmt.quat_to_axis_angle(q), expected, atol=1e-7)
