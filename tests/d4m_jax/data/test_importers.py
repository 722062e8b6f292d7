"""LIBERO HDF5 and LeRobot v2 importers: round trips and errors naming file, key and shape."""

import json
import os

import h5py
import numpy as np
import pytest

from d4m_jax.data import episodes, lerobot_import, libero_import

# mp4v is lossy: on these 16x16 test frames the mean absolute error measured 3.8-5.9 grey levels
# (OpenCV's default quality); a one-frame shift gives ~14, a flip ~25, the other camera ~46. The
# bound 9 leaves room for other codec builds and still catches any of those mistakes.
_MP4_MEAN_ABS = 9.0


def test_libero_round_trip(tmp_path, layouts):
  src = tmp_path / "libero" / "libero_spatial"
  a = layouts.write_libero_file(str(src / "pick_up_the_bowl_demo.hdf5"), [5, 9],
                                language="pick up the black bowl")
  b = layouts.write_libero_file(str(src / "open_the_drawer_demo.hdf5"), [4],
                                language="open the top drawer", seed=7)
  out = tmp_path / "out"
  summary = libero_import.import_libero_hdf5(tmp_path / "libero", out)
  assert summary["episodes"] == 3 and summary["steps"] == 18 and len(summary["files"]) == 2
  dest = out / "libero_spatial" / "pick_up_the_bowl_demo.hdf5"
  assert os.path.isfile(dest)
  assert os.path.isfile(out / "libero_spatial" / "open_the_drawer_demo.hdf5")
  with h5py.File(dest) as f:
    attrs = f["data"].attrs
    assert attrs["macros_image_convention"] == "opencv"  # converted to upright
    assert json.loads(attrs["problem_info"])["language_instruction"] == "pick up the black bowl"
    assert attrs["bddl_file_content"].startswith("(define")
    assert attrs["suite"] == "libero_spatial" and attrs["num_demos"] == 2 and attrs["total"] == 14
    assert f["data/demo_1"].attrs["model_file"] == "<mujoco model='libero'/>"
  with episodes.open_episodes(out) as ds:
    assert len(ds) == 3
    by_task = {(ds.infos[i].task, ds.infos[i].demo): i for i in range(len(ds))}
    for task, demos in (("pick_up_the_bowl", a), ("open_the_drawer", b)):
      for k, arrays in enumerate(demos):
        ep = ds[by_task[(task, f"demo_{k}")]]
        for key, value in arrays.items():
          got = (ep.frames | ep.proprio)[key[4:]] if key.startswith("obs/") else (
            ep.actions if key == "actions" else ep.states if key == "states" else ep.extras[key])
          np.testing.assert_array_equal(got, value, err_msg=f"{task} demo_{k} {key}")
        np.testing.assert_array_equal(ep.attrs["init_state"], arrays["states"][0])
    assert ds[0].language in ("pick up the black bowl", "open the top drawer")


def test_libero_files_without_attributes_need_a_convention(tmp_path, layouts):
  path = str(tmp_path / "s" / "put_the_bowl_on_the_plate_demo.hdf5")
  demos = layouts.write_libero_file(path, [3], with_attrs=False)
  with pytest.raises(ValueError, match=f"{path}: /data attr 'macros_image_convention' is None"):
    libero_import.import_libero_hdf5(path, tmp_path / "out")
  libero_import.import_libero_hdf5(path, tmp_path / "out", image_convention="opengl")
  with episodes.open_episodes(tmp_path / "out") as ds:
    assert ds[0].language == "put the bowl on the plate"  # rebuilt from the name, as OpenVLA
    np.testing.assert_array_equal(ds[0].frames["agentview_rgb"], demos[0]["obs/agentview_rgb"])


def test_lerobot_round_trip(tmp_path, layouts):
  src = str(tmp_path / "lerobot")
  eps = [(6, "pick up the bowl"), (9, "open the drawer"), (5, "pick up the bowl")]
  written = layouts.write_lerobot(src, eps)
  out = tmp_path / "out"
  summary = lerobot_import.import_lerobot(src, out, suite="libero_lerobot")
  assert summary["episodes"] == 3 and summary["steps"] == 20 and summary["fps"] == 10
  files = sorted(os.listdir(out / "libero_lerobot"))
  assert files == ["open_the_drawer_demo.hdf5", "pick_up_the_bowl_demo.hdf5"]
  with episodes.open_episodes(out) as ds:
    got = {(i.task, i.demo): n for n, i in enumerate(ds.infos)}
    # Episodes 0 and 2 share a task: demo_0 and demo_1 of its file, in episode order.
    for e, key in ((0, ("pick_up_the_bowl", "demo_0")), (2, ("pick_up_the_bowl", "demo_1")),
                   (1, ("open_the_drawer", "demo_0"))):
      ep = ds[got[key]]
      assert ep.language == eps[e][1] and ep.num_steps == eps[e][0]
      assert ep.attrs["episode_index"] == e
      np.testing.assert_array_equal(ep.actions, written[e]["action"])
      np.testing.assert_array_equal(ep.proprio["state"], written[e]["observation.state"])
      for cam, name in (("observation.images.image", "agentview_rgb"),
                        ("observation.images.wrist_image", "eye_in_hand_rgb")):
        err = np.abs(ep.frames[name].astype(float) - written[e][cam]).mean()
        assert err < _MP4_MEAN_ABS, (e, name, err)
  # flip="horizontal" mirrors every frame (LeRobot LIBERO copies vs pinhole renders).
  info, rows, tasks = lerobot_import.read_meta(src)
  plain = lerobot_import.read_episode(src, info, rows[1], tasks, lerobot_import.DEFAULT_CAMERA_MAP,
                                      "none")
  mirrored = lerobot_import.read_episode(src, info, rows[1], tasks,
                                         lerobot_import.DEFAULT_CAMERA_MAP, "horizontal")
  np.testing.assert_array_equal(mirrored.frames["agentview_rgb"],
                                plain.frames["agentview_rgb"][:, :, ::-1])


def test_lerobot_png_images_in_parquet_are_exact(tmp_path, layouts):
  src = str(tmp_path / "openpi")
  written = layouts.write_lerobot(src, [(4, "put the bowl on the plate")], images="image")
  lerobot_import.import_lerobot(src, tmp_path / "out")
  with episodes.open_episodes(tmp_path / "out") as ds:
    ep = ds[0]
    # PNG is lossless: the frames come back bit-exact.
    np.testing.assert_array_equal(ep.frames["agentview_rgb"],
                                  written[0]["observation.images.image"])
    np.testing.assert_array_equal(ep.frames["eye_in_hand_rgb"],
                                  written[0]["observation.images.wrist_image"])


def _video(src, e=0, cam="observation.images.image"):
  return os.path.join(src, f"videos/chunk-000/{cam}/episode_{e:06d}.mp4")


def test_lerobot_inconsistencies_name_file_key_and_shape(tmp_path, layouts):
  src = str(tmp_path / "lr")
  layouts.write_lerobot(src, [(6, "a task")])
  out = tmp_path / "out"
  # A video with one frame too few.
  layouts.write_mp4(_video(src), layouts.frames(5))
  with pytest.raises(ValueError, match=r"episode_000000.mp4: video 'observation.images.image' has "
                     r"5 frames, expected 6"):
    lerobot_import.import_lerobot(src, out)
  # Frames of another size than meta/info.json says.
  layouts.write_mp4(_video(src), layouts.frames(6, 16, 24))
  with pytest.raises(ValueError, match=r"frames are \(16, 24\), meta/info.json "
                     r"features\['observation.images.image'\] says \(16, 16\)"):
    lerobot_import.import_lerobot(src, out)
  layouts.write_mp4(_video(src), layouts.frames(6))
  # An action column of another width than the features entry.
  meta = os.path.join(src, "meta", "info.json")
  with open(meta) as f:
    info = json.load(f)
  info["features"]["action"]["shape"] = [6]
  with open(meta, "w") as f:
    json.dump(info, f)
  with pytest.raises(ValueError, match=r"episode_000000.parquet: column 'action' has shape "
                     r"\(6, 7\), expected \(6, 6\)"):
    lerobot_import.import_lerobot(src, out)
  # episodes.jsonl disagreeing with the parquet row count.
  info["features"]["action"]["shape"] = [7]
  with open(meta, "w") as f:
    json.dump(info, f)
  with open(os.path.join(src, "meta", "episodes.jsonl"), "w") as f:
    f.write(json.dumps({"episode_index": 0, "tasks": ["a task"], "length": 8}) + "\n")
  with pytest.raises(ValueError, match=r"episode_000000.parquet: 6 rows, but "
                     r"meta/episodes.jsonl gives episode 0 length 8"):
    lerobot_import.import_lerobot(src, out)
  # A v3 dataset is refused up front.
  info["codebase_version"] = "v3.0"
  with open(meta, "w") as f:
    json.dump(info, f)
  with pytest.raises(ValueError, match=r"info.json: codebase_version 'v3.0'"):
    lerobot_import.import_lerobot(src, out)
  assert not [p for p in out.rglob("*") if p.is_file()]  # nothing (half-)written
