"""Checkpoint round trip across meshes, keep-N, reopen, metadata, mismatch errors, atomicity."""

import glob
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx
from jax.sharding import NamedSharding, PartitionSpec as P

from d4m_jax.training import checkpoint as ckpt
from d4m_jax.training import optimizer as opt

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))


class _Net(nnx.Module):
  def __init__(self, rngs):
    self.lin = nnx.Linear(8, 16, rngs=rngs)
    self.norm = nnx.RMSNorm(16, rngs=rngs)


def _train_state(mesh, spec_fn):
  _, params = nnx.split(_Net(nnx.Rngs(0)), nnx.Param)
  tx = opt.make_optimizer(opt.OptimConfig())
  opt_state = tx.init(params)
  # One real update so the moments are non-zero and distinguishable.
  grads = jax.tree.map(lambda x: jnp.full_like(x, 0.3), params)
  updates, opt_state = tx.update(grads, opt_state, params)
  params = optax.apply_updates(params, updates)
  state = {"params": params, "opt": opt_state, "step": jnp.int32(1)}
  return jax.tree.map(lambda x: jax.device_put(x, NamedSharding(mesh, spec_fn(x))), state)


def _spec_8(x):  # 1-D mesh "x" of 8: shard dims that divide.
  if x.ndim == 2:
    return P(None, "x")
  if x.ndim == 1:
    return P("x")
  return P()


def _spec_2x4(x):  # Different mesh and different axes.
  if x.ndim == 2:
    return P("b", "a")
  if x.ndim == 1:
    return P(("a", "b"))
  return P()


def _abstract(state, mesh, spec_fn):
  def one(x):
    return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=NamedSharding(mesh, spec_fn(x)))

  return jax.tree.map(one, state)


def _replicated_target(shape):
  sharding = NamedSharding(jax.make_mesh((8,), ("x",)), P())
  return {"w": jax.ShapeDtypeStruct(shape, jnp.float32, sharding=sharding)}


def test_round_trip_onto_a_different_mesh(tmp_path):
  mesh8 = jax.make_mesh((8,), ("x",))
  mesh24 = jax.make_mesh((2, 4), ("a", "b"))
  state = _train_state(mesh8, _spec_8)
  with ckpt.CheckpointManager(tmp_path / "ck") as mngr:
    assert mngr.save(1, state, config={"lr": 1e-4, "mesh": [8]})
    target = _abstract(state, mesh24, _spec_2x4)
    restored = mngr.restore(1, target)
  assert isinstance(restored["params"], nnx.State)
  assert jax.tree.structure(restored) == jax.tree.structure(state)
  for a, b, t in zip(jax.tree.leaves(state), jax.tree.leaves(restored), jax.tree.leaves(target)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # Bit-exact: no arithmetic.
    assert b.sharding == t.sharding and b.dtype == t.dtype
  # The restored optimizer state is usable: metrics read back the saved step's lr.
  lr = float(opt.optimizer_metrics(restored["opt"])["train/lr"])
  assert lr == pytest.approx(0.6 * 2**-14.5, rel=1e-6)


def test_keep_n_interval_reopen_and_metadata(tmp_path):
  d = tmp_path / "ck"
  state = {"w": jnp.arange(4.0)}
  with ckpt.CheckpointManager(d, max_to_keep=2, save_interval_steps=2) as mngr:
    saved = [mngr.save(s, {"w": state["w"] + s}, config={"s": s}) for s in range(1, 8)]
    assert saved == [False, True, False, True, False, True, False]
    assert mngr.save(7, jax.tree.map(lambda x: x + 7, state), config={"s": 7}, force=True)
    assert mngr.all_steps() == [6, 7]
  # Old step directories are gone from disk, not just hidden.
  assert sorted(p for p in os.listdir(d) if p.isdigit()) == ["6", "7"]
  with ckpt.CheckpointManager(d) as reopened:
    assert reopened.latest_step() == 7
    meta = reopened.restore_metadata()
    assert meta == {"step": 7, "config": {"s": 7}}
    target = _replicated_target((4,))
    np.testing.assert_array_equal(np.asarray(reopened.restore(6, target)["w"]), np.arange(4.0) + 6)
    # A different target dtype is cast on read (values here are exact in bf16).
    bf16 = {"w": jax.ShapeDtypeStruct((4,), jnp.bfloat16, sharding=target["w"].sharding)}
    as_bf16 = reopened.restore(6, bf16)["w"]
    assert as_bf16.dtype == jnp.bfloat16
    np.testing.assert_array_equal(np.asarray(as_bf16, np.float32), np.arange(4.0) + 6)
    with pytest.raises(FileNotFoundError, match="step 2 .*available: \\[6, 7\\]"):
      reopened.restore(2, target)
    with pytest.raises(TypeError, match="'config' is not JSON-serialisable"):
      reopened.save(8, state, config={"dtype": jnp.float32})
    with pytest.raises(ValueError, match=r"reserved keys \['step'\]"):
      reopened.save(8, state, metadata={"step": 3})
    assert reopened.save(8, state, metadata={"wall_time": 12.5})
    assert reopened.restore_metadata(8) == {"step": 8, "config": {}, "wall_time": 12.5}


def test_mismatched_target_names_key_paths_and_shapes(tmp_path):
  mesh8 = jax.make_mesh((8,), ("x",))
  state = _train_state(mesh8, _spec_8)
  with ckpt.CheckpointManager(tmp_path / "ck") as mngr:
    mngr.save(1, state)
    widen = lambda path, x: (
      jax.ShapeDtypeStruct((8, 32), x.dtype, sharding=x.sharding)
      if jax.tree_util.keystr(path) == "['params']['lin']['kernel'].value"
      else x
    )
    target = jax.tree_util.tree_map_with_path(widen, _abstract(state, mesh8, _spec_8))
    expected = r"shape mismatch at params\.lin\.kernel\.value: stored \(8, 16\), target \(8, 32\)"
    with pytest.raises(ValueError, match=expected):
      mngr.restore(1, target)
    extra = dict(_abstract(state, mesh8, _spec_8))
    extra["ema"] = jax.ShapeDtypeStruct((3,), jnp.float32, sharding=NamedSharding(mesh8, P()))
    del extra["step"]
    with pytest.raises(ValueError) as info:
      mngr.restore(1, extra)
    assert "missing in checkpoint: ema (target shape (3,))" in str(info.value)
    assert "not in target: step (stored shape ())" in str(info.value)
    no_sharding = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state)
    with pytest.raises(ValueError, match=r"has no \.sharding"):
      mngr.restore(1, no_sharding)


def _tmp_dirs(d):
  return glob.glob(os.path.join(d, "*orbax-checkpoint-tmp*"))


def test_failed_commit_keeps_last_good_checkpoint(tmp_path, monkeypatch):
  from orbax.checkpoint._src.path import atomicity

  d = str(tmp_path / "ck")
  target = _replicated_target((4,))
  # max_to_keep=1: keep-N must not delete step 1 for a step 2 that never committed.
  with ckpt.CheckpointManager(d, max_to_keep=1) as mngr:
    mngr.save(1, {"w": jnp.ones(4)})
    mngr.wait_until_finished()

    async def failing_finalize(self):
      raise OSError("disk vanished during commit")

    monkeypatch.setattr(atomicity.AtomicRenameTemporaryPath, "finalize", failing_finalize)
    mngr.save(2, {"w": jnp.full(4, 2.0)})
    with pytest.raises(OSError, match="disk vanished"):
      mngr.wait_until_finished()
    monkeypatch.undo()
    assert mngr.latest_step() == 1
    assert os.path.isdir(os.path.join(d, "1"))
    np.testing.assert_array_equal(np.asarray(mngr.restore(None, target)["w"]), np.ones(4))


def test_killed_save_is_invisible_after_restart(tmp_path):
  d = str(tmp_path / "ck")
  target = _replicated_target((4,))
  with ckpt.CheckpointManager(d) as mngr:
    mngr.save(1, {"w": jnp.ones(4)}, config={"good": True})
  # A separate process writes step 2 completely, then dies (os._exit: no
  # cleanup, like a SIGKILL) at the moment it would commit by renaming.
  script = textwrap.dedent(f"""
    import os
    import jax.numpy as jnp
    from orbax.checkpoint._src.path import atomicity
    from d4m_jax.training import checkpoint as ckpt

    item_finalize = atomicity.AtomicRenameTemporaryPath.finalize

    async def die_at_step_commit(self):
      if not self.get_final().name.isdigit():
        return await item_finalize(self)  # Item dirs inside the step commit normally.
      os._exit(17)

    atomicity.AtomicRenameTemporaryPath.finalize = die_at_step_commit
    mngr = ckpt.CheckpointManager({d!r})
    mngr.save(2, {{"w": jnp.full(4, 2.0)}})
    mngr.wait_until_finished()
    os._exit(0)  # Not reached if the commit was attempted.
  """)
  env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
  env["XLA_FLAGS"] = ""  # One CPU device is enough here.
  proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, timeout=120)
  assert proc.returncode == 17, proc.stderr.decode()[-2000:]
  leftovers = _tmp_dirs(d)
  assert len(leftovers) == 1, leftovers
  # Both items were fully written into the tmp step directory before the kill.
  assert sorted(x for x in os.listdir(leftovers[0]) if not x.startswith("_")) == ["meta", "state"]
  with ckpt.CheckpointManager(d) as mngr:
    assert mngr.all_steps() == [1]
    assert mngr.restore_metadata() == {"step": 1, "config": {"good": True}}
    np.testing.assert_array_equal(np.asarray(mngr.restore(None, target)["w"]), np.ones(4))
    # The interrupted step can be saved again over the leftover tmp directory.
    assert mngr.save(2, {"w": jnp.full(4, 2.0)})
    assert mngr.latest_step() == 2
  assert not _tmp_dirs(d)


def test_check_finite():
  ckpt.check_finite({"train/loss": jnp.float32(0.5), "train/n": jnp.int32(3), "tag": "x"}, step=7)
  with pytest.raises(ckpt.NonFiniteError) as info:
    bad = {"train/loss": jnp.float32(jnp.nan), "train/grad_norm": np.array([1.0, np.inf])}
    ckpt.check_finite(bad, step=12, last_good_step=10)
  msg = str(info.value)
  assert "step 12" in msg and "train/loss=nan" in msg and "train/grad_norm=1 of 2 entries" in msg
  assert "last good checkpoint: step 10" in msg
  assert info.value.names == ["train/loss", "train/grad_norm"] and info.value.last_good_step == 10
  with pytest.raises(ckpt.NonFiniteError, match="none saved yet"):
    ckpt.check_finite({"train/loss": float("inf")}, step=1)


def test_manager_check_finite_names_latest_step(tmp_path):
  with ckpt.CheckpointManager(tmp_path / "ck") as mngr:
    mngr.save(4, {"w": jnp.ones(2)})
    mngr.check_finite({"train/loss": 1.0}, step=5)
    expected = r"at step 5: train/loss=nan; last good checkpoint: step 4"
    with pytest.raises(ckpt.NonFiniteError, match=expected):
      mngr.check_finite({"train/loss": jnp.nan}, step=5)
