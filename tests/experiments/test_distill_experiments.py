"""experiments.distill / ablate_steps: the tiny variant end to end, the 2B state's shapes."""

import json
import os

import numpy as np
import pytest

from experiments import ablate_steps
from experiments import distill
from d4m_jax.distill import evaluation as distill_eval
from experiments.configs import distill as distill_config


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
  workdir = tmp_path_factory.mktemp("distill_tiny")
  lines = []
  report = distill.run(distill_config.get_config("tiny"), str(workdir), log_fn=lines.append,
                       json_path=str(workdir / "out.json"))
  return workdir, report, lines


@pytest.mark.slow  # ~1.5-2 min on a busy 2-core CPU with a warm XLA cache, several cold
def test_tiny_variant_end_to_end(tiny_run):
  workdir, report, lines = tiny_run
  rows = report["rows"]
  assert [(r["model"], r["steps"]) for r in rows] == [
    ("teacher", 2), ("teacher", 1), ("student", 2), ("student", 1)]
  for r in rows:
    # Sampled latents decode to real videos: bounded, finite scores (no NaN in any sampler).
    assert 0.0 < r["ssim"] <= 1.0 and np.isfinite(r["psnr"]) and 0.0 <= r["lpips"] < 2.0
    assert r["sec_per_video"] > 0 and r["fvd"] is None and "fvd" in r["skipped"]
  assert set(report["stage_seconds"]) == {"teacher", "distill", "evaluate"}
  assert report["decoder_sensitivity"] > distill_eval.MIN_DECODER_SENSITIVITY  # preview reads z
  m = report["distill_last_metrics"]
  assert m["step"] == 3 and all(np.isfinite(v) for v in m.values())
  # Checkpoints, the table (workdir and --json) and GT | teacher | student videos on disk.
  assert os.listdir(workdir / "distill" / "ckpt") and os.listdir(workdir / "teacher" / "ckpt")
  with open(workdir / "out.json") as f:
    assert json.load(f)["rows"][0]["steps"] == 2
  assert (workdir / "results" / "table.json").exists()
  gifs = [p for p in report["videos"].values() if p.endswith(".gif")]
  assert len(gifs) == 2 and all(os.path.getsize(p) > 0 for p in gifs)
  import cv2

  ok, anim = cv2.imreadanimation(gifs[0])
  # 3 latent frames -> 9 preview frames; 8 x 8 latents -> 64 px; three panels side by side.
  assert ok and len(anim.frames) == 9 and anim.frames[0].shape == (64, 3 * 64, 3)
  assert "| student | 1 |" in "\n".join(lines)


@pytest.mark.slow  # shares the tiny run's fixture
def test_rerun_reuses_finished_stages(tiny_run):
  workdir, _, _ = tiny_run
  lines = []
  cfg = distill_config.get_config("tiny")
  assert distill.stage_teacher(cfg, str(workdir), None, lines.append) == str(workdir / "teacher")
  assert any("[teacher] reusing" in s for s in lines)


def test_cosmos_2b_state_shapes_on_cpu():
  info = distill.abstract_state(distill_config.get_config("cosmos_2b"))
  # The 2B Video2World DiT (cosmos_dit.md: ~1.96B parameters) and heads on blocks 13 / 20 / 27.
  assert 1.9e9 < info["teacher_params"] < 2.1e9
  assert info["indices"] == (13, 20, 27)
  kernel = info["state"].d_params["block_13"]["conv1"]["kernel"]
  assert kernel.shape == (3, 3, 3, 2048, 256)
  assert info["state"].g_ema is not None  # EMA of the generator


def test_decoder_sensitivity_flags_a_collapsed_decoder():
  z = np.random.default_rng(1).normal(size=(2, 3, 4, 4, 16)).astype(np.float32)
  assert distill_eval.decoder_sensitivity(distill_eval.latent_preview, z) > 10.0
  constant = lambda latent: np.full((latent.shape[0], 9, 32, 32, 3), 128, np.uint8)
  assert distill_eval.decoder_sensitivity(constant, z) == 0.0


def test_step_plot_and_table_format():
  rows = [{"model": "teacher", "steps": s, "fvd": 100.0 / s, "ssim": 0.5 + s / 100,
           "psnr": 20 + s / 5, "lpips": 0.3 - s / 200, "sec_per_video": 0.1 * s}
          for s in (1, 5, 10, 20, 35)]
  img = ablate_steps.plot_rows(rows)
  assert img.shape == (240, 5 * 320, 3) and img.dtype == np.uint8
  assert (img < 250).mean() > 0.01  # lines and text were drawn
  table = distill.format_table(rows)
  assert table.count("\n") == 6 and "| teacher | 35 |" in table
