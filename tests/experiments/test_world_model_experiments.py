"""The world-model entry points run end to end: model_info, adapt (synthetic and shards), bench."""

import subprocess
import sys

import numpy as np
import pytest

from d4m_jax.data import latent_shards
from experiments import adapt
from experiments.configs import adapt as adapt_config


def _run(*args, timeout=600):
  out = subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=timeout)
  assert out.returncode == 0, out.stderr[-3000:]
  return out.stdout


def test_model_info_counts_and_keys():
  out = _run("experiments.model_info", "--model", "dit", "--preset", "cosmos_2b", "--keys")
  lines = out.strip().splitlines()
  assert lines[0] == "dit cosmos_2b: 1,956,413,440 parameters (567 tensors)"  # 4 + 28 blocks x 20 + 3
  assert "net.blocks.0.self_attn.q_proj.weight (2048, 2048)" in lines
  assert "net.blocks.27.cross_attn.k_proj.weight (2048, 1024)" in lines
  assert "net.x_embedder.proj.1.weight (2048, 72)" in lines
  assert len(lines) == 1 + 567
  out14 = _run("experiments.model_info", "--preset", "cosmos_14b")
  assert "14,265,285,632 parameters" in out14


def _tiny(**trainer):
  config = adapt_config.get_config("tiny")
  with config.unlocked():
    for k, v in trainer.items():
      setattr(config.trainer, k, v)
  return config


def test_adapt_on_synthetic_data(tmp_path):
  logs = []
  metrics = adapt.run(_tiny(num_steps=4, log_every=2, save_every=2, eval_every=2), str(tmp_path), logs.append)
  assert metrics["step"] == 4 and np.isfinite(metrics["train/loss"]) and "eval/loss" in metrics
  assert any(l.startswith("step 4/4") for l in logs)
  assert sorted(int(p.name) for p in (tmp_path / "ckpt").iterdir() if p.name.isdigit()) == [2, 4]


def test_adapt_reads_a_real_latent_dataset_path(tmp_path):
  rng = np.random.default_rng(0)
  data = tmp_path / "latents"
  data.mkdir()
  latent_shards.write_shard(
    data / "shard-00000.npz", rng.normal(size=(3, 4, 8, 8, 16)).astype(np.float16),
    rng.normal(size=(3, 5, 32)).astype(np.float16),
  )
  config = _tiny(num_steps=2, log_every=1, save_every=0, eval_every=0)
  with config.unlocked():
    config.data.kind = "shards"
    config.data.path = str(data)
  metrics = adapt.run(config, str(tmp_path / "run"))
  assert metrics["step"] == 2 and np.isfinite(metrics["train/loss"])


def test_bench_dit_prints_a_table_on_cpu():
  out = _run("experiments.bench_dit", "--preset", "tiny", "--frames", "4", "--height", "8",
             "--width", "8", "--text_tokens", "4", "--remat", "save_attention", "--steps", "1")
  assert "| save_attention |" in out and "MFU" in out
