"""ActionDataset: contract samples from episode files (frames, proprio and actions encode t)."""

import numpy as np
import pytest

from d4m_jax import text as text_lib
from d4m_jax.act import config as act_config
from d4m_jax.act import dataset as act_data
from d4m_jax.act import history
from d4m_jax.data import episodes as episodes_lib
from d4m_jax.data import keyframes
from d4m_jax.data import loader as loader_lib

CONTRACT = {"images", "proprio", "text", "actions", "is_pad", "imagined"}


def _cfg(**kw):
  # tiny: image 32, 8 imagined keyframes at 32, text_dim 16; 3 history frames, chunk 4.
  return act_config.get_config("tiny", **{"num_history": 3, "chunk_size": 4, **kw})


@pytest.fixture
def data(write_act_episodes):
  """Two files: task a (demos of 5 and 12 steps), task b (9 steps), frames 16 x 16."""
  files = [write_act_episodes("a", [5, 12]), write_act_episodes("b", [9])]
  episodes = episodes_lib.EpisodeDataset(files)
  yield episodes
  episodes.close()


def _dataset(episodes, cfg=None, **kw):
  cfg = cfg or _cfg()
  normalizer = act_data.fit_normalizer(episodes)
  encoder = text_lib.HashTextEncoder(length=6, dim=cfg.text_dim)
  oracle = act_data.OracleKeyframes(episodes, cfg) if cfg.use_imagination else None
  return act_data.ActionDataset(episodes, cfg, normalizer, oracle, encoder, **kw)


def test_examples_match_the_contract(data):
  cfg = _cfg()
  ds = _dataset(data, cfg)
  assert len(ds) == 5 + 12 + 9  # every (episode, step)
  shapes = {
    "images": ((cfg.num_frames, 2, 32, 32, 3), np.uint8), "proprio": ((8,), np.float32),
    "text": ((6, 16), np.float32), "actions": ((4, 7), np.float32), "is_pad": ((4,), np.bool_),
    "imagined": ((8, 32, 32, 3), np.uint8),
  }
  for i in (0, 4, 5, len(ds) - 1):
    ex = ds.example(i)
    assert set(ex) == CONTRACT
    for k, (shape, dtype) in shapes.items():
      assert ex[k].shape == shape and ex[k].dtype == dtype, k
  # The no-imagination ablation drops the key (and needs no source).
  ex = _dataset(data, _cfg(use_imagination=False)).example(0)
  assert set(ex) == CONTRACT - {"imagined"}
  with pytest.raises(ValueError, match="no imagined source"):
    act_data.ActionDataset(data, cfg, act_data.fit_normalizer(data), None,
                           text_lib.HashTextEncoder(length=6, dim=16))


def test_history_frames_are_the_steps_history_indices_names(data):
  cfg = _cfg()
  ds = _dataset(data, cfg)
  seen = []
  for i in range(len(ds)):
    e, t = ds.locate(i)
    seen.append((e, t))
    img = ds.example(i)["images"]  # [S, N, H, W, 3], constant frames: pixel = (t, demo, tag)
    np.testing.assert_array_equal(img[:, 0, 0, 0, 0], history.history_indices(t, 3))
    assert np.all(img[:, :, :, :, 1] == int(data.infos[e].demo[5:]))
    assert np.all(img[:, 0, ..., 2] == 7) and np.all(img[:, 1, ..., 2] == 200)  # camera order
  assert seen == [(e, t) for e in range(3) for t in range(data.infos[e].num_steps)]


def test_chunk_padding_and_is_pad_at_the_episode_end(data):
  cfg = _cfg(chunk_size=8)
  ds = _dataset(data, cfg)
  raw = act_data.read_small_arrays(data)[1][0]  # episode 0, 5 steps
  for t in range(5):
    ex = ds.example(t)
    rows = np.arange(t, t + 8)
    np.testing.assert_array_equal(ex["is_pad"], rows >= 5)
    # Past the end the chunk repeats the last action; 1e-5: float32 z-scoring round trip.
    np.testing.assert_allclose(ds.normalizer.unnormalize_actions(ex["actions"]),
                               raw[np.minimum(rows, 4)], atol=1e-5)


def test_normalisation_round_trip_and_statistics(data):
  ds = _dataset(data)
  proprio_raw, actions_raw = act_data.read_small_arrays(data)
  z = np.stack([ds.example(i)["proprio"] for i in range(len(ds))])
  # Every step is one sample, so the z-scored proprio of all samples has mean 0 and std 1 in each
  # dimension whose std is above the floor; 1e-4: float32 sums over 26 rows. Dimension 5 (ee_ori
  # z) is constant: its std is floored, so it stays 0 instead of blowing up.
  np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-4)
  np.testing.assert_allclose(np.delete(z.std(0), 5), 1.0, atol=1e-4)
  assert ds.normalizer.proprio_std[5] == np.float32(1e-2) and np.all(z[:, 5] == 0)
  e, t = ds.locate(7)
  np.testing.assert_allclose(z[7] * ds.normalizer.proprio_std + ds.normalizer.proprio_mean,
                             proprio_raw[e][t], atol=1e-5)
  # Proprio is PROPRIO_KEYS concatenated in order: ee_pos (3), ee_ori (3), gripper_states (2).
  np.testing.assert_allclose(proprio_raw[e][t], [t, 1, 0.5 * t, -t, t + 1, 0, 0.01 * t,
                                                 -0.01 * t], atol=1e-6)
  assert actions_raw[e][t][0] == t


def test_oracle_keyframes_are_the_files_frames_at_the_keyframe_indices(data):
  cfg = _cfg(imagined_camera="eye_in_hand")
  oracle = act_data.OracleKeyframes(data, cfg)
  for e in range(len(data)):
    video = oracle.imagined(e)
    steps = keyframes.keyframe_indices(data.infos[e].num_steps, cfg.num_imagined)
    assert video.shape == (8, 32, 32, 3) and video.dtype == np.uint8
    np.testing.assert_array_equal(video[:, 0, 0, 0], steps)
    assert np.all(video[..., 2] == 200)
  # The bounded LRU: a hit is the same (read-only) array, a third episode evicts the oldest.
  lru = act_data.OracleKeyframes(data, cfg, cache_episodes=2)
  first = lru.imagined(0)
  assert lru.imagined(0) is first and not first.flags.writeable
  lru.imagined(1), lru.imagined(2)
  assert len(lru._lru) == 2 and lru.imagined(0) is not first
  np.testing.assert_array_equal(lru.imagined(0), first)
  # At the stored size the frames are returned exactly as stored (no resampling).
  same = act_data.OracleKeyframes(data, _cfg(imagined_size=16))
  np.testing.assert_array_equal(same.imagined(1), data.frames(1, "agentview_rgb",
                                                              keyframes.keyframe_indices(12, 8)))


def test_epoch_loader_batches_the_dataset(data):
  plain = _dataset(data)
  cached = _dataset(data, cache_episodes=2)  # LRU of 2 decoded episodes, 3 in the data
  with loader_lib.EpochLoader(cached, 4, seed=3, prefetch=1) as loader:
    for step in range(8):  # runs into the second epoch (26 samples)
      batch = loader.batch(step)
      index = loader.indices(step)
      assert set(batch) == CONTRACT and batch["images"].shape == (4, 4, 2, 32, 32, 3)
      for row, i in enumerate(index):
        for k, v in plain.example(int(i)).items():
          np.testing.assert_array_equal(batch[k][row], v)
  assert len(cached._cache) <= 2


def test_missing_proprio_key_names_file_demo_and_key(write_act_episodes):
  path = write_act_episodes("c", [4], drop=("ee_ori",))
  with episodes_lib.EpisodeDataset([path]) as episodes:
    with pytest.raises(ValueError, match=r"c_demo\.hdf5.*demo_0.*'ee_ori'"):
      act_data.fit_normalizer(episodes)


def test_missing_camera_and_wrong_widths_are_named(data):
  with pytest.raises(ValueError, match=r"a_demo\.hdf5.*demo_0.*'wrist_rgb'"):
    _dataset(data, _cfg(cameras=("agentview", "wrist")))
  with pytest.raises(ValueError, match=r"expected \[L, 16\]"):
    act_data.ActionDataset(data, _cfg(use_imagination=False), act_data.fit_normalizer(data),
                           None, text_lib.HashTextEncoder(length=6, dim=12), episode_ids=[0])
  with pytest.raises(ValueError, match=r"a_demo\.hdf5: /data/demo_0 actions is \[T, 7\], "
                     r"ActConfig expects \[T, 6\]"):
    _dataset(data, _cfg(action_dim=6, use_imagination=False))
  with pytest.raises(KeyError, match="do b"):
    act_data.ActionDataset(data, _cfg(use_imagination=False), act_data.fit_normalizer(data),
                           None, {"do a": np.zeros((6, 16))})


def test_split_is_per_file_disjoint_and_deterministic(write_act_episodes):
  files = [write_act_episodes("a", [3] * 10), write_act_episodes("b", [3] * 4),
           write_act_episodes("c", [3])]
  with episodes_lib.EpisodeDataset(files) as episodes:
    train, val = act_data.split_episodes(episodes, 0.1, seed=0)
    assert sorted(train + val) == list(range(15)) and not set(train) & set(val)
    files_of = lambda ids: [episodes.infos[i].file for i in ids]
    # a: 1 of 10; b: round(0.4) = 0 raised to 1; c (one demo) stays in training.
    assert [files_of(val).count(f) for f in files] == [1, 1, 0]
    assert act_data.split_episodes(episodes, 0.1, seed=0) == (train, val)
    assert act_data.split_episodes(episodes, 0.1, seed=1) != (train, val)
    ds = _dataset(episodes, _cfg(use_imagination=False), episode_ids=val)
    assert len(ds) == 6 and {ds.locate(i)[0] for i in range(len(ds))} == set(val)
