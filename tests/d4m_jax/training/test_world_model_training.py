"""The sharded world-model train step and loop: equivalence, resume, learning, NaN guard, scale."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from d4m_jax import sharding as shd
from d4m_jax.data import synthetic
from d4m_jax.models import dit, dit_config
from d4m_jax.training import checkpoint as ckpt_lib
from d4m_jax.training import ema as ema_lib
from d4m_jax.training import optimizer as optim_lib
from d4m_jax.training import train_state as ts_lib
from d4m_jax.training import train_step as step_lib
from d4m_jax.training import trainer
from d4m_jax.training import world_model_loss as wml

BATCH_LOGICAL = {"latent": (shd.BATCH, shd.TIME), "text": (shd.BATCH,)}


def _setup(model_cfg, lr=1e-3):
  graphdef, _ = dit.init_abstract(model_cfg)
  tx = optim_lib.make_optimizer(optim_lib.OptimConfig(lr=lr, schedule="constant"))
  init_fn = ts_lib.make_init_fn(lambda r: dit.DiT(model_cfg, rngs=r), tx, use_ema=True)
  loss_cfg = wml.WorldModelLossConfig()
  loss_fn = lambda p, b, r: wml.world_model_loss(p, graphdef, b, r, loss_cfg)
  step_fn = step_lib.make_train_step(loss_fn, tx, ema_lib.ema_gamma(0.1))
  return graphdef, tx, init_fn, loss_fn, step_fn, loss_cfg


def _data(**kw):
  args = dict(batch_size=4, frames=4, height=8, width=8, text_tokens=8, text_dim=32)
  args.update(kw)
  return synthetic.SyntheticLatentVideos(**args)


def test_sharded_loss_and_gradients_equal_single_device():
  cfg = dit_config.tiny_config(dtype="float32")
  _, tx, init_fn, loss_fn, _, _ = _setup(cfg)
  batch = _data().batch(0)
  out = {}
  for shape in [(1, 1, 1, 1), (2, 2, 2, 1)]:
    n = int(np.prod(shape))
    mesh = shd.make_mesh(shd.MeshConfig(*shape), jax.devices()[:n])
    state, _, _ = ts_lib.create_train_state(init_fn, tx, jax.random.key(0), mesh, shd.DEFAULT_RULES)
    bs = step_lib.batch_sharding(BATCH_LOGICAL, mesh, shd.DEFAULT_RULES, {k: v.shape for k, v in batch.items()})

    @jax.jit
    def grads(params, batch):
      with shd.use_mesh(mesh):
        return jax.value_and_grad(loss_fn, has_aux=True)(params, batch, jax.random.key(5))

    (loss, _), g = grads(state.params, trainer.to_global(batch, bs))
    out[shape] = (float(loss), jax.device_get(g))
  # Same math, different reduction order across 8 shards: float32 round-off only.
  assert out[(2, 2, 2, 1)][0] == pytest.approx(out[(1, 1, 1, 1)][0], rel=1e-5)
  jax.tree.map(
    lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-6),
    out[(2, 2, 2, 1)][1], out[(1, 1, 1, 1)][1],
  )


class _Crashing:
  """Wraps a dataset and raises at ``crash_at`` (a kill between checkpoints)."""

  def __init__(self, inner, crash_at):
    self.inner, self.crash_at = inner, crash_at

  def batch(self, step):
    if step == self.crash_at:
      raise KeyboardInterrupt(f"simulated kill at step {step}")
    return self.inner.batch(step)


def _train(workdir, steps, dataset, save_every=3, **kw):
  cfg = dit_config.tiny_config()
  _, tx, init_fn, _, step_fn, _ = _setup(cfg)
  mesh = shd.make_mesh(shd.MeshConfig(fsdp=2), jax.devices()[:2])
  logs = []
  metrics = trainer.train(
    workdir=workdir,
    config=trainer.TrainerConfig(num_steps=steps, log_every=1, save_every=save_every, seed=0, **kw),
    mesh=mesh, rules=shd.DEFAULT_RULES, init_fn=init_fn, optimizer=tx, step_fn=step_fn,
    dataset=dataset, batch_logical=BATCH_LOGICAL, log_fn=logs.append,
  )
  return metrics, logs


def _losses(logs):
  out = {}
  for line in logs:
    if line.startswith("step "):
      step = int(line.split()[1].split("/")[0])
      out[step] = float(line.split("| loss ")[1].split()[0])
  return out


def test_killed_and_resumed_run_matches_uninterrupted(tmp_path):
  data = _data()
  _, straight = _train(tmp_path / "a", 5, data)
  with pytest.raises(KeyboardInterrupt):
    _train(tmp_path / "b", 5, _Crashing(data, crash_at=4))  # dies after the step-3 checkpoint
  assert ckpt_lib.CheckpointManager(tmp_path / "b" / "ckpt").latest_step() == 3
  _, resumed = _train(tmp_path / "b", 5, data)
  assert any("resumed" in l and "step 3" in l for l in resumed)
  a, b = _losses(straight), _losses(resumed)
  assert sorted(b) == [4, 5]
  for step in (4, 5):  # same batch, same noise (fold_in(step)), same restored state
    assert b[step] == pytest.approx(a[step], rel=1e-6)


class _Poisoned:
  def __init__(self, inner, bad_step):
    self.inner, self.bad_step = inner, bad_step

  def batch(self, step):
    b = dict(self.inner.batch(step))
    if step >= self.bad_step:
      b["latent"] = np.full_like(b["latent"], np.nan)
    return b


def test_non_finite_loss_stops_with_clear_error_and_keeps_last_good_checkpoint(tmp_path):
  with pytest.raises(ckpt_lib.NonFiniteError, match=r"step 5.*checkpoint.*3|3.*step 5") as e:
    _train(tmp_path, 8, _Poisoned(_data(), bad_step=4))
  assert e.value.last_good_step == 3
  mngr = ckpt_lib.CheckpointManager(tmp_path / "ckpt")
  assert mngr.all_steps() == [3]
  cfg = dit_config.tiny_config()
  _, tx, init_fn, _, _, _ = _setup(cfg)
  mesh = shd.make_mesh(shd.MeshConfig(fsdp=2), jax.devices()[:2])
  _, _, abstract = ts_lib.create_train_state(init_fn, tx, jax.random.key(0), mesh, shd.DEFAULT_RULES)
  restored = mngr.restore(3, abstract)
  assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(restored.params))


def test_short_tiny_run_lowers_the_deterministic_eval_loss(tmp_path):
  cfg = dit_config.tiny_config()
  graphdef, tx, init_fn, _, step_fn, loss_cfg = _setup(cfg, lr=2e-3)
  data = _data(batch_size=8)
  mesh = shd.make_mesh(shd.MeshConfig(fsdp=2), jax.devices()[:2])
  logs = []
  trainer.train(
    workdir=tmp_path,
    config=trainer.TrainerConfig(num_steps=60, log_every=60, save_every=0, eval_every=60),
    mesh=mesh, rules=shd.DEFAULT_RULES, init_fn=init_fn, optimizer=tx, step_fn=step_fn,
    dataset=data, batch_logical=BATCH_LOGICAL, log_fn=logs.append,
    eval_fn=lambda p, b: wml.eval_loss(p, graphdef, b, loss_cfg),
    eval_batch=data.batch(10_000),
  )
  evals = [float(l.split("eval/loss ")[1].split()[0]) for l in logs if "eval/loss" in l]
  assert len(evals) == 2, logs  # at the first step and at the end
  # 60 Adam steps on structured data: measured ~45% drop; 20% leaves margin for seeds/BLAS.
  assert evals[1] < 0.8 * evals[0], evals


@pytest.mark.parametrize("preset,context", [("cosmos_2b", 2), ("cosmos_14b", 8)])
def test_large_presets_build_shard_and_lower(preset, context):
  """The 2B / 14B train states get sharded layouts on 8 devices and the step lowers (no compile)."""
  cfg = dit_config.get_preset(preset)
  graphdef, abstract_params = dit.init_abstract(cfg)
  tx = optim_lib.make_optimizer(optim_lib.preset("v2w_2b"))
  init_fn = ts_lib.make_init_fn(lambda r: dit.DiT(cfg, rngs=r), tx, use_ema=True)
  mesh = shd.make_mesh(shd.MeshConfig(fsdp=8 // context, context=context))
  abstract = jax.eval_shape(init_fn, jax.random.key(0))
  shardings = ts_lib.state_shardings(abstract, tx, mesh, shd.DEFAULT_RULES)
  kernel = shardings.params["blocks"]["mlp"]["layer1"]["kernel"]
  expected = ("fsdp", "context") if context < 8 else "context"  # size-1 mesh axes are dropped
  assert kernel.spec == jax.sharding.PartitionSpec(None, expected, None)
  # Every large tensor is split 8 ways: per-device state bytes ~ total / 8.
  total = sum(np.prod(a.shape) * a.dtype.itemsize for a in jax.tree.leaves(abstract))
  per_device = sum(
    np.prod(s.shard_shape(a.shape)) * a.dtype.itemsize
    for a, s in zip(jax.tree.leaves(abstract), jax.tree.leaves(shardings))
  )
  assert per_device < total / 8 * 1.01
  if preset == "cosmos_2b":
    loss_cfg = wml.WorldModelLossConfig()
    loss_fn = lambda p, b, r: wml.world_model_loss(p, graphdef, b, r, loss_cfg)
    step = step_lib.make_train_step(loss_fn, tx, ema_lib.ema_gamma(0.1))
    shapes = {"latent": (4, 24, 54, 96, 16), "text": (4, 512, 1024)}  # 480p, 93 frames, 4 clips
    bs = step_lib.batch_sharding(BATCH_LOGICAL, mesh, shd.DEFAULT_RULES, shapes)
    batch = {k: jax.ShapeDtypeStruct(v, jnp.float32, sharding=bs[k]) for k, v in shapes.items()}
    state = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shardings)
    jitted = step_lib.jit_train_step(step, shardings, bs, mesh, shd.DEFAULT_RULES)
    lowered = jitted.lower(state, batch, jax.random.key(0))
    out_state, metrics = lowered.out_info
    assert out_state.params["blocks"]["mlp"]["layer1"]["kernel"].shape == (28, 2048, 8192)
    assert "all-to-all" in lowered.as_text() or "all_to_all" in lowered.as_text()  # Ulysses CP
