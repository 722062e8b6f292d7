"""EpochLoader: epoch permutations, determinism under prefetch, resume, global sharded batches."""

import jax
import numpy as np
import pytest

from d4m_jax import sharding as shd
from d4m_jax.data import loader as loader_lib
from d4m_jax.training import checkpoint as ckpt_lib


class Counting:
  """N examples ``{"x": [2, 3] filled with i, "y": [4] = i + arange}``; records reads."""

  def __init__(self, n):
    self.n, self.reads = n, []

  def __len__(self):
    return self.n

  def example(self, i):
    self.reads.append(i)
    return {"x": np.full((2, 3), i, np.float32), "y": i + np.arange(4, dtype=np.float32)}


def _ids(batch):
  return np.asarray(batch["x"])[:, 0, 0].astype(int).tolist()


def test_every_example_once_per_epoch_and_pure_permutations():
  with loader_lib.EpochLoader(Counting(10), 3, seed=5, prefetch=0) as ld:
    seen = sum((ld.indices(s).tolist() for s in range(10)), [])  # 30 samples = 3 epochs
    for e in range(3):
      assert sorted(seen[10 * e : 10 * e + 10]) == list(range(10))
      assert seen[10 * e : 10 * e + 10] == ld.permutation(e).tolist()
    assert ld.permutation(0).tolist() != ld.permutation(1).tolist()
    assert ld.position(4) == loader_lib.Position(epoch=1, index=2)  # 12 samples in
    again = loader_lib.EpochLoader(Counting(10), 3, seed=5, prefetch=0)
    assert [again.indices(s).tolist() for s in (7, 2)] == [ld.indices(7).tolist(),
                                                           ld.indices(2).tolist()]
    other = loader_lib.EpochLoader(Counting(10), 3, seed=6, prefetch=0)
    assert other.permutation(0).tolist() != ld.permutation(0).tolist()
    assert _ids(ld.batch(4)) == ld.indices(4).tolist()


def test_prefetch_gives_the_same_batches_in_any_access_order():
  plain = loader_lib.EpochLoader(Counting(7), 4, seed=1, prefetch=0)
  with loader_lib.EpochLoader(Counting(7), 4, seed=1, prefetch=3) as fetched:
    order = [0, 1, 2, 3, 9, 10, 4, 4, 11]
    for s in order:
      b = fetched.batch(s)
      np.testing.assert_array_equal(b["y"], plain.batch(s)["y"])
    # Sequential use keeps up to 3 batches in flight ahead of the step asked for.
    assert set(fetched._futures) == {12, 13, 14}  # pylint: disable=protected-access


def test_resume_from_a_checkpointed_position(tmp_path):
  run = loader_lib.EpochLoader(Counting(11), 4, seed=3, prefetch=2)
  uninterrupted = [_ids(run.batch(s)) for s in range(9)]
  # Save the position at step 5 in the checkpoint metadata, as a training loop would.
  with ckpt_lib.CheckpointManager(tmp_path / "ckpt", async_save=False) as mngr:
    mngr.save(5, {"w": jax.numpy.zeros(2)}, metadata={"data": run.state(5)}, force=True)
  run.close()
  with ckpt_lib.CheckpointManager(tmp_path / "ckpt", async_save=False) as mngr:
    meta = mngr.restore_metadata(5)
  assert meta["data"] == {"step": 5, "epoch": 1, "index": 9, "seed": 3, "num_examples": 11,
                          "batch_size": 4}
  with loader_lib.EpochLoader(Counting(11), 4, seed=3) as resumed:
    resumed.restore(meta["data"])
    assert [_ids(resumed.batch(s)) for s in range(5, 9)] == uninterrupted[5:]
  # A different batch size continues the same example sequence from the saved position.
  flat = sum(uninterrupted, [])
  with loader_lib.EpochLoader(Counting(11), 3, seed=3, prefetch=0) as other:
    other.restore(meta["data"], step=100)
    assert sum((_ids(other.batch(s)) for s in range(100, 104)), []) == flat[20:32]
    with pytest.raises(ValueError, match="step 93 is before the restored position"):
      other.batch(93)  # would start 21 samples before sample 20
  with pytest.raises(ValueError, match="num_examples = 11, this loader 12"):
    loader_lib.EpochLoader(Counting(12), 4, seed=3).restore(meta["data"])
  with pytest.raises(ValueError, match="seed = 3, this loader 4"):
    loader_lib.EpochLoader(Counting(11), 4, seed=4).restore(meta["data"])


def test_global_batch_is_sharded_over_eight_devices():
  assert jax.device_count() == 8
  mesh = shd.make_mesh(shd.MeshConfig(data=2, fsdp=-1, context=1, tensor=1))
  src = Counting(20)
  with loader_lib.EpochLoader(src, 8, seed=0, mesh=mesh, prefetch=1,
                              batch_logical={"x": (shd.BATCH,), "y": (shd.BATCH,)}) as ld:
    batch = ld.batch(3)
    host = ld.host_batch(3)
    for k in ("x", "y"):
      arr = batch[k]
      assert isinstance(arr, jax.Array) and arr.shape == host[k].shape
      assert arr.sharding.spec[0] == ("data", "fsdp") and all(
        a is None for a in arr.sharding.spec[1:])
      assert len(arr.addressable_shards) == 8
      for shard in arr.addressable_shards:  # each device holds exactly its row of the batch
        assert shard.data.shape[0] == 1
        np.testing.assert_array_equal(np.asarray(shard.data), host[k][shard.index])
      np.testing.assert_array_equal(np.asarray(arr), host[k])
  # One read per row of the global batch (rows shared by entries are fetched once). No prefetch
  # here: a background thread reading ahead would add its own reads to the count.
  src = Counting(20)
  with loader_lib.EpochLoader(src, 8, seed=0, mesh=mesh, prefetch=0,
                              batch_logical={"x": (shd.BATCH,), "y": (shd.BATCH,)}) as ld:
    src.reads.clear()  # the constructor read example 0 for the shapes
    ld.global_batch(5)
    assert sorted(src.reads) == sorted(ld.indices(5).tolist())
