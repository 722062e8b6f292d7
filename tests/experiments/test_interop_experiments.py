"""``experiments.export`` and ``experiments.import_weights`` run on checkpoints the test writes."""

import json
import subprocess
import sys

import jax
import ml_dtypes
import numpy as np
from flax import nnx

from d4m_jax.export import checkpoints, families, tensor_files
from d4m_jax.training import checkpoint as ckpt_lib
from d4m_jax.training import optimizer as optim_lib
from d4m_jax.training import train_state as ts_lib


def _run(*args, ok=True):
  out = subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=300)
  assert (out.returncode == 0) == ok, out.stderr[-3000:]
  return out.stdout + out.stderr


def _checkpoint(directory, family, preset, with_ema):
  """A TrainState checkpoint (random params, AdamW moments, optional EMA) at step 4."""
  cfg = family.make_config(preset, {})
  rng = np.random.default_rng(0)
  params = jax.tree.map(lambda s: rng.standard_normal(s.shape).astype(s.dtype),
                        family.abstract_params(cfg))
  optimizer = optim_lib.make_optimizer(optim_lib.preset("v2w_2b"))
  ema = jax.tree.map(lambda x: x * 0.5, params) if with_ema else None
  state = ts_lib.TrainState(step=np.int32(4), params=params, opt_state=optimizer.init(params),
                            ema=ema)
  with ckpt_lib.CheckpointManager(directory, async_save=False) as mngr:
    mngr.save(4, state, config={"model": {"preset": preset, "overrides": {}}})
  return state


def _same(a, b):
  la, lb = jax.tree.leaves(nnx.to_pure_dict(a)), jax.tree.leaves(nnx.to_pure_dict(b))
  return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb))


def test_dit_export_then_import_cli(tmp_path):
  state = _checkpoint(tmp_path / "run" / "ckpt", families.DIT, "tiny", with_ema=True)
  out = tmp_path / "export" / "dit.safetensors"
  pt_args = ("--pt", str(tmp_path / "export" / "dit.pt")) if _has_torch() else ()
  log = _run("experiments.export", "--checkpoint", str(tmp_path / "run"), "--out", str(out),
             *pt_args)
  assert "exported dit tiny step 4 (ema, fp32): 47 tensors" in log
  sidecar = json.loads((tmp_path / "export" / "dit.json").read_text())
  assert sidecar["config"]["num_heads"] == 4 and sidecar["weights"] == "ema"
  assert sidecar["step"] == 4 and sidecar["preset"] == "tiny"
  with tensor_files.StateDictFile(out) as f:
    assert all(k.startswith("net.") for k in f.keys()) and len(f.keys()) == 47

  source = pt_args[1] if pt_args else str(out)
  log = _run("experiments.import_weights", "--from", source, "--preset", "tiny",
             "--out", str(tmp_path / "imported"))
  assert "imported dit tiny: 47 tensors" in log
  back, _, info = checkpoints.read_weights(tmp_path / "imported", families.DIT)
  assert info["preset"] == "tiny" and _same(back, state.ema)  # bit-exact through fp32 files


def test_tokenizer_export_then_import_cli(tmp_path):
  state = _checkpoint(tmp_path / "ckpt", families.TOKENIZER, "tiny", with_ema=False)
  out = tmp_path / "vae.safetensors"
  log = _run("experiments.export", "--model", "tokenizer", "--checkpoint", str(tmp_path / "ckpt"),
             "--raw", "--dtype", "bf16", "--out", str(out))
  assert "exported tokenizer tiny step 4 (params, bf16)" in log
  _run("experiments.import_weights", "--model", "tokenizer", "--preset", "tiny", "--from", str(out),
       "--out", str(tmp_path / "imported"))
  back, _, _ = checkpoints.read_weights(tmp_path / "imported", families.TOKENIZER)
  # bf16 on disk: the import is the round-to-nearest-even bf16 value of each fp32 parameter.
  rounded = jax.tree.map(lambda x: x.astype(ml_dtypes.bfloat16).astype(np.float32), state.params)
  assert _same(back, rounded)


def _has_torch():
  try:
    import torch  # noqa: F401
  except ImportError:
    return False
  return True
