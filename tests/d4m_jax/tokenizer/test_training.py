"""Training lowers reconstruction error; the synthetic and HDF5-episode video sources."""

import jax
import numpy as np
import optax
import pytest

from d4m_jax.tokenizer import config as tok_config
from d4m_jax.tokenizer import losses, vae, video_data


def test_tiny_training_lowers_reconstruction_error():
  # Base width 8 fitting one batch of four 5-frame 16 x 16 synthetic clips with Adam at 3e-3
  # for 40 steps (the library loss: L1 + edge term on a reparameterised sample, plus KL),
  # evaluated on the same clips through the deterministic posterior-mean path.
  cfg = tok_config.tiny_config(base_dim=8)
  loss_cfg = losses.TokenizerLossConfig(l1_weight=1.0, edge_weight=0.5)
  graphdef, params = vae.init_params(cfg, jax.random.key(0))
  batch = video_data.SyntheticVideos(batch_size=4, frames=5, height=16, width=16, seed=1).batch(0)
  opt = optax.adam(3e-3)
  opt_state = opt.init(params)

  @jax.jit
  def step(params, opt_state, rng):
    grads, metrics = jax.grad(losses.tokenizer_loss, has_aux=True)(
      params, graphdef, batch, vae.rbg_key(rng), loss_cfg)
    updates, opt_state = opt.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, metrics

  evaluate = jax.jit(lambda p: losses.eval_metrics(p, graphdef, batch, loss_cfg))
  before = {k: float(v) for k, v in evaluate(params).items()}
  for i in range(40):
    params, opt_state, metrics = step(params, opt_state, jax.random.key(i))
    assert np.isfinite(float(metrics["train/l1"]))
  after = {k: float(v) for k, v in evaluate(params).items()}
  # Measured on XLA-CPU: eval L1 0.408 -> 0.232, PSNR 11.9 -> 15.8 dB. The bounds keep about
  # half of that improvement as margin (init and reduction order vary across XLA versions)
  # and still fail if the loss does not train the model.
  assert after["eval/l1"] < 0.75 * before["eval/l1"]
  assert after["eval/psnr"] > before["eval/psnr"] + 2.0


def test_synthetic_videos_are_deterministic_and_moving():
  data = video_data.SyntheticVideos(batch_size=2, frames=5, height=16, width=16, crop=8, seed=3)
  a, b = data.batch(7)["video"], data.batch(7)["video"]
  assert a.shape == (2, 5, 8, 8, 3) and a.dtype == np.uint8
  np.testing.assert_array_equal(a, b)
  assert not np.array_equal(a, data.batch(8)["video"])
  full = video_data.SyntheticVideos(batch_size=2, frames=5, height=32, width=32, seed=3).batch(0)
  assert np.abs(np.diff(full["video"].astype(np.int16), axis=1)).max() > 0  # shapes move


def test_episode_clips_read_collect_layout(tmp_path, write_episodes):
  path = tmp_path / "pick_demo.hdf5"
  clips = write_episodes(path, convention="opengl")
  ds = video_data.EpisodeVideoClips(tmp_path, batch_size=2, frames=5, split="train",
                                    holdout_demos=1)
  assert ds.num_demos == 2 and ds.num_clips == 2 * (12 - 5 + 1)
  # Clip 1 of demo 0 is frames 1-5, flipped upright from the "opengl" (bottom-row-first) file.
  np.testing.assert_array_equal(ds.clip(1), clips[0, 1:6, ::-1])
  assert ds.batch(0)["video"].shape == (2, 5, 16, 16, 3)
  ds.close()
  ev = video_data.EpisodeVideoClips(path, batch_size=1, frames=5, split="eval", holdout_demos=1)
  np.testing.assert_array_equal(ev.clip(0), clips[2, 0:5, ::-1])
  ev.close()
  with pytest.raises(ValueError, match="no demo has >= 13 frames"):
    video_data.EpisodeVideoClips(path, batch_size=1, frames=13)
  with pytest.raises(ValueError, match="missing dataset /data/demo_0/obs/wrist"):
    video_data.EpisodeVideoClips(path, batch_size=1, frames=5, image_key="wrist")


def test_uncropped_batches_are_the_whole_frames_of_the_crops(tmp_path, write_episodes):
  # batch(step, crop=False) must give the clips the crops were cut from: train_tokenizer
  # measures the latent statistics on them (whole frames are what gets encoded later).
  write_episodes(tmp_path / "pick_demo.hdf5", size=16)
  sources = [
    video_data.EpisodeVideoClips(tmp_path, batch_size=3, frames=5, crop=8),
    video_data.SyntheticVideos(batch_size=3, frames=5, height=16, width=16, crop=8),
  ]
  for ds in sources:
    crops, full = ds.batch(2)["video"], ds.batch(2, crop=False)["video"]
    assert crops.shape == (3, 5, 8, 8, 3) and full.shape == (3, 5, 16, 16, 3)
    for c, f in zip(crops, full):
      windows = [f[:, y : y + 8, x : x + 8] for y in range(9) for x in range(9)]
      assert any(np.array_equal(c, w) for w in windows)
  sources[0].close()
