"""``experiments.train_tokenizer`` end to end on a small HDF5 file in the collect layout."""

import json
import os

import cv2
import pytest

from d4m_jax.tokenizer import config as tok_config
from d4m_jax.tokenizer import saved
from experiments import train_tokenizer
from experiments.configs import tokenizer as tok_configs


@pytest.mark.parametrize("variant", ["tiny", "test", "wan2.1"])
def test_config_variants_build_model_configs(variant):
  c = tok_configs.get_config(variant)
  cfg = tok_config.get_preset(c.model.preset, **train_tokenizer._clean(c.model.overrides))
  assert cfg.z_dim == 16 and (cfg.spatial_compression, cfg.temporal_compression) == (8, 4)
  assert (c.data.frames - 1) % 4 == 0 and c.eval.window % 4 == 0


@pytest.mark.slow  # ~1 min of CPU: compiles the train, eval and report programs
def test_train_tokenizer_on_episode_file(tmp_path, write_episodes):
  (tmp_path / "data").mkdir()
  write_episodes(tmp_path / "data" / "pick_demo.hdf5")
  config = tok_configs.get_config("test")
  with config.unlocked():
    config.data.path = str(tmp_path / "data")
    config.data.holdout_demos = 1
    config.data.train_crop = 8  # training crops; the latent statistics need whole frames
  workdir = str(tmp_path / "run")
  lines = []
  report = train_tokenizer.run(config, workdir, log_fn=lines.append)
  assert report["steps"] == config.trainer.num_steps
  assert any(line.startswith("step 4/4") for line in lines)
  for name in ("reconstructions.png", "recon_metrics.json", "latent_stats.json",
               saved.CONFIG_FILE, saved.WEIGHTS_FILE):
    assert os.path.isfile(os.path.join(workdir, name)), name
  assert 5.0 < report["psnr"] < 60.0 and 0.0 < report["ssim"] <= 1.0
  assert report["latent_shape"] == [8, 2, 2, 2, 16]  # 8 held-out clips, [1 + 1, 16 / 8, 16 / 8]
  with open(os.path.join(workdir, "recon_metrics.json")) as f:
    assert json.load(f)["psnr"] == pytest.approx(report["psnr"])
  # The grid shows the first 4 clips, each with 5 GT | recon pairs (2-pixel white gaps).
  grid = cv2.imread(os.path.join(workdir, "reconstructions.png"))
  assert grid.shape == (4 * 18 - 2, 5 * 34 - 2, 3)
  # The saved tokenizer reproduces the reported reconstruction quality from its own files.
  graphdef, params, cfg = saved.load_tokenizer(workdir)
  with open(os.path.join(workdir, "latent_stats.json")) as f:
    stats = json.load(f)
  assert list(cfg.latent_mean) == pytest.approx(stats["latent_mean"])
  # Measured on whole 16 x 16 frames (1 batch of 4 clips x [2, 2, 2] latents), not on the
  # 8 x 8 crops the model trained on ([2, 1, 1] latents, all border): regression test.
  assert stats["num_positions"] == config.eval.stats_batches * config.data.batch_size * 2 * 2 * 2
  again, _ = train_tokenizer.reconstruction_report(
    graphdef, params, cfg, train_tokenizer.build_datasets(config)[1]["video"], config.eval.window)
  assert again["psnr"] == pytest.approx(report["psnr"], abs=1e-3)
  # A second call with the same config reuses the run instead of training again.
  lines.clear()
  assert train_tokenizer.run(config, workdir, log_fn=lines.append)["psnr"] == report["psnr"]
  assert lines and lines[0].startswith("reusing the finished tokenizer run")
