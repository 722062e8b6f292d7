"""Episode reader (collect / LIBERO layout) and keyframe compression."""

import fractions
import os

import h5py
import numpy as np
import pytest

from d4m_jax.data import episode_writer, episodes, keyframes


def test_reads_libero_file_upright_with_language_and_lazy_frames(tmp_path, layouts):
  path = str(tmp_path / "libero_spatial" / "pick_up_the_bowl_demo.hdf5")
  demos = layouts.write_libero_file(path, [7, 12], language="pick up the black bowl")
  with episodes.open_episodes(tmp_path) as ds:
    assert len(ds) == 2 and [i.num_steps for i in ds.infos] == [7, 12]
    ep = ds[1]
    assert ep.task == "pick_up_the_bowl" and ep.language == "pick up the black bowl"
    assert ep.source == (path, "demo_1")
    # Stored bottom row first ("opengl"); the reader returns the original upright frames.
    np.testing.assert_array_equal(ep.frames["agentview_rgb"], demos[1]["obs/agentview_rgb"])
    np.testing.assert_array_equal(ep.actions, demos[1]["actions"])
    np.testing.assert_array_equal(ep.states, demos[1]["states"])
    np.testing.assert_array_equal(ep.proprio["joint_states"], demos[1]["obs/joint_states"])
    np.testing.assert_array_equal(ep.extras["robot_states"], demos[1]["robot_states"])
    assert sorted(ep.frames) == ["agentview_rgb", "eye_in_hand_rgb"]
    # Lazy reads: repeated, unordered indices give exactly those rows.
    idx = [5, 0, 5, 11, 3]
    np.testing.assert_array_equal(ds.frames(1, "eye_in_hand_rgb", idx),
                                  demos[1]["obs/eye_in_hand_rgb"][idx])
    with pytest.raises(KeyError, match="depth_rgb"):
      ds.frames(0, "depth_rgb", [0])
    with pytest.raises(IndexError, match=r"\[0, 7\)"):
      ds.frames(0, "agentview_rgb", [7])


def test_directory_listing_skips_hidden_temporaries(tmp_path, layouts):
  layouts.write_libero_file(str(tmp_path / "s" / "a_demo.hdf5"), [3])
  (tmp_path / "s" / ".a_demo.hdf5.x1.tmp").write_bytes(b"partial")
  (tmp_path / "s" / ".b_demo.hdf5").write_bytes(b"partial")
  assert episodes.find_demo_files(tmp_path) == [str(tmp_path / "s" / "a_demo.hdf5")]
  with pytest.raises(FileNotFoundError, match="missing'?: no such file or directory"):
    episodes.find_demo_files(tmp_path / "s" / "missing")
  (tmp_path / "empty").mkdir()
  with pytest.raises(FileNotFoundError, match=r"no \*_demo.hdf5 files below it"):
    episodes.find_demo_files(tmp_path / "empty")


@pytest.mark.parametrize("damage, pattern", [
  ("obs_length", r"demo_0/obs/agentview_rgb has shape \(5, 16, 16, 3\), expected leading T = 6"),
  ("num_samples", r"num_samples = 9 but /data/demo_0/actions has shape \(6, 7\)"),
  ("image_dtype", r"obs/agentview_rgb has shape \(6, 16, 16, 3\) dtype float32, expected"),
  ("convention", r"'macros_image_convention' is 'upside', expected"),
  ("no_actions", r"/data/demo_0 has no 'actions' dataset"),
  ("states", r"demo_0/states has shape \(4, 10\), expected leading T = 6"),
])
def test_inconsistent_files_name_file_key_and_shape(tmp_path, layouts, damage, pattern):
  path = str(tmp_path / "t_demo.hdf5")
  layouts.write_libero_file(path, [6])
  with h5py.File(path, "r+") as f:
    g = f["data/demo_0"]
    if damage == "obs_length":
      x = g["obs/agentview_rgb"][:5]
      del g["obs/agentview_rgb"]
      g["obs/agentview_rgb"] = x
    elif damage == "num_samples":
      g.attrs["num_samples"] = 9
    elif damage == "image_dtype":
      x = g["obs/agentview_rgb"][:].astype(np.float32)
      del g["obs/agentview_rgb"]
      g["obs/agentview_rgb"] = x
    elif damage == "convention":
      f["data"].attrs["macros_image_convention"] = "upside"
    elif damage == "no_actions":
      del g["actions"]
    elif damage == "states":
      x = g["states"][:4]
      del g["states"]
      g["states"] = x
  with pytest.raises(ValueError, match=pattern) as err:
    episodes.open_episodes(path)
  assert path in str(err.value)


def test_non_hdf5_file_is_named(tmp_path):
  bad = tmp_path / "x_demo.hdf5"
  bad.write_bytes(b"not an hdf5 file at all")
  with pytest.raises(ValueError, match=f"{bad}: not a readable HDF5 file"):
    episodes.open_episodes(bad)


def test_writer_round_trip_and_atomicity(tmp_path, layouts):
  ep = episodes.Episode(
    frames={"agentview_rgb": layouts.frames(4)}, actions=np.ones((4, 7)), states=None,
    proprio={"state": np.zeros((4, 8), np.float32)}, language="open the drawer", task="drawer",
    source=("src", "episode_0"), attrs={"episode_index": 3},
  )
  path = str(tmp_path / "s" / "drawer_demo.hdf5")
  episode_writer.write_episode_file(path, [ep, ep], {"language": "open the drawer",
                                                     "task_name": "drawer", "meta": {"a": 1}})
  assert os.listdir(tmp_path / "s") == ["drawer_demo.hdf5"]  # no temporaries left
  with episodes.open_episodes(path) as ds:
    back = ds[1]
    assert back.states is None and back.language == "open the drawer" and back.task == "drawer"
    np.testing.assert_array_equal(back.frames["agentview_rgb"], ep.frames["agentview_rgb"])
    assert back.attrs["episode_index"] == 3 and back.attrs["num_samples"] == 4
  bad = dataclass_replace(ep, actions=np.ones((3, 7)))
  with pytest.raises(ValueError, match=r"obs/agentview_rgb has shape \(4, 16, 16, 3\), expected "
                     r"leading T = 3"):
    episode_writer.write_episode_file(path, [ep, bad], {})
  # The failed write left the previous file in place and no temporary behind.
  assert os.listdir(tmp_path / "s") == ["drawer_demo.hdf5"]
  with episodes.open_episodes(path) as ds:
    assert len(ds) == 2


def dataclass_replace(ep, **kw):
  import dataclasses

  return dataclasses.replace(ep, **kw)


@pytest.mark.parametrize("t, n", [(150, 93), (93, 93), (1000, 93), (40, 93), (7, 9), (1, 5),
                                  (2, 93), (300, 17)])
def test_keyframe_indices_follow_the_floor_formula(t, n):
  idx = keyframes.keyframe_indices(t, n)
  # Exact rational floor(i / n * T), i = 0 .. n - 1.
  expected = [int(fractions.Fraction(i, n) * t) for i in range(n)]
  assert idx.tolist() == expected and idx.dtype == np.int64
  assert idx[0] == 0 and idx[-1] <= t - 1 and np.all(np.diff(idx) >= 0)
  if t >= n:  # distinct, spaced T / n apart (within one step)
    assert len(set(idx.tolist())) == n and np.all(np.abs(np.diff(idx) - t / n) < 1)
  else:  # T < n: every step appears floor(n / T) or ceil(n / T) times, in order
    counts = np.bincount(idx, minlength=t)
    assert counts.min() >= n // t and counts.max() <= -(-n // t) and counts.sum() == n


def test_keyframe_endpoint_and_errors():
  idx = keyframes.keyframe_indices(150, 93, endpoint=True)
  assert idx[0] == 0 and idx[-1] == 149 and len(idx) == 93
  assert keyframes.keyframe_indices(10, 1, endpoint=True).tolist() == [0]
  with pytest.raises(ValueError, match="T=0"):
    keyframes.keyframe_indices(0, 93)


def test_compress_keeps_source_steps_aligned(tmp_path, layouts):
  path = str(tmp_path / "t_demo.hdf5")
  demos = layouts.write_libero_file(path, [23])
  with episodes.open_episodes(path) as ds:
    ep = ds[0]
    clip = keyframes.compress(ep, 9)
    steps = clip.source_steps
    assert steps.tolist() == keyframes.keyframe_indices(23, 9).tolist() and clip.num_steps == 23
    frames = demos[0]["obs/agentview_rgb"][steps]
    np.testing.assert_array_equal(clip.frames["agentview_rgb"], frames)
    np.testing.assert_array_equal(clip.actions, demos[0]["actions"][steps])
    np.testing.assert_array_equal(clip.states, demos[0]["states"][steps])
    np.testing.assert_array_equal(clip.proprio["ee_pos"], demos[0]["obs/ee_pos"][steps])
    np.testing.assert_array_equal(ds.frames(0, "agentview_rgb", steps), frames)
