"""Epoch-shuffled, resumable, prefetched batches as global ``jax.Array``s sharded over the mesh.

Order: epoch e visits every example once in the order ``permutation(e)``, a pure function of
(seed, e). Batches take ``batch_size`` consecutive examples of that sequence and run on into the
next epoch's permutation when an epoch does not divide evenly, so no example is dropped or
repeated within an epoch. The position before a batch is ``(epoch, index)`` (the next example's
place in its epoch's permutation); with the anchor "step s0 starts at position p0",
``batch(step)`` is a pure function of step, which is the ``trainer.Dataset`` protocol.

Resume: ``state(step)`` is a JSON dict (position, seed, dataset size) for the checkpoint
metadata; ``restore(state)`` re-anchors the loader so the next batch starts exactly where the
saved run stopped, even if the batch size changed in between. Restoring onto a dataset of another
size or seed is refused (the order would not be the same).

Global arrays: with a mesh, each batch entry is assembled with ``jax.make_array_from_callback``
under the sharding of its logical axes (``BATCH`` over data x fsdp by default). Every process
fetches only the rows its addressable devices hold, so the same code runs multi-process.
Without a mesh, batches are host NumPy arrays.

Prefetch: a background thread prepares the next ``prefetch`` steps while the caller trains on the
current one; asking for a step out of order simply recomputes it (the result is the same).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
from typing import Any, Mapping, Protocol

import jax
import numpy as np

from d4m_jax import sharding as shd
from d4m_jax.training import train_step as step_lib


@functools.lru_cache(maxsize=4)
def _permutation(seed: int, num_examples: int, epoch: int) -> np.ndarray:
  # Cached: consecutive batches mostly share an epoch, and a permutation costs O(N).
  perm = np.random.default_rng([seed, epoch]).permutation(num_examples)
  perm.setflags(write=False)
  return perm


class ExampleSource(Protocol):
  """Random access to N examples, each a dict of NumPy arrays of fixed shapes."""

  def __len__(self) -> int: ...

  def example(self, index: int) -> Mapping[str, np.ndarray]: ...


@dataclasses.dataclass(frozen=True)
class Position:
  """``index``-th example of epoch ``epoch``'s permutation."""

  epoch: int
  index: int


class EpochLoader:
  """Deterministic epoch-shuffled batches of an ``ExampleSource`` (see the module docstring)."""

  def __init__(
    self,
    source: ExampleSource,
    batch_size: int,
    *,
    seed: int = 0,
    shuffle: bool = True,
    mesh: jax.sharding.Mesh | None = None,
    rules: shd.Rules = shd.DEFAULT_RULES,
    batch_logical: Mapping[str, tuple] | None = None,
    prefetch: int = 2,
  ):
    """Args:
      source: the examples.
      batch_size: global batch B.
      seed: shuffling seed.
      shuffle: False visits examples in index order every epoch.
      mesh: device mesh for global arrays; None gives host NumPy batches.
      rules: logical -> mesh axis rules.
      batch_logical: logical axes per entry, e.g. ``{"latent": (BATCH, TIME)}`` (default
        ``(BATCH,)`` for every entry).
      prefetch: batches prepared ahead in a background thread (0: none, no thread).

    Raises:
      ValueError: an empty source, batch_size < 1 or prefetch < 0.
    """
    self.num_examples = len(source)
    if self.num_examples < 1 or batch_size < 1 or prefetch < 0:
      raise ValueError(f"EpochLoader: need a non-empty source, batch_size >= 1 and prefetch >= 0, "
                       f"got {self.num_examples} examples, {batch_size}, {prefetch}")
    self.source, self.batch_size, self.seed, self.shuffle = source, batch_size, seed, shuffle
    self.mesh, self.rules, self.prefetch = mesh, rules, prefetch
    first = source.example(0)
    self.example_shapes = {k: tuple(np.shape(v)) for k, v in first.items()}
    self.shardings = None
    if mesh is not None:
      shapes = {k: (batch_size,) + s for k, s in self.example_shapes.items()}
      self.shardings = step_lib.batch_sharding(batch_logical or {}, mesh, rules, shapes)
    self._anchor_step, self._anchor_sample = 0, 0
    self._pool = concurrent.futures.ThreadPoolExecutor(1) if prefetch else None
    self._futures: dict[int, concurrent.futures.Future] = {}

  # --- order -------------------------------------------------------------------------------
  def permutation(self, epoch: int) -> np.ndarray:
    """[N] example order of ``epoch`` (a pure function of seed and epoch)."""
    if not self.shuffle:
      return np.arange(self.num_examples)
    return _permutation(int(self.seed), self.num_examples, int(epoch))

  def _sample(self, step: int) -> int:
    sample = self._anchor_sample + (int(step) - self._anchor_step) * self.batch_size
    if sample < 0:
      raise ValueError(f"EpochLoader: step {step} is before the restored position (step "
                       f"{self._anchor_step})")
    return sample

  def position(self, step: int) -> Position:
    """The position before the batch of ``step``."""
    epoch, index = divmod(self._sample(step), self.num_examples)
    return Position(epoch, index)

  def indices(self, step: int) -> np.ndarray:
    """[B] example indices of the batch of ``step``."""
    start = self._sample(step)
    samples = np.arange(start, start + self.batch_size)
    epochs, places = np.divmod(samples, self.num_examples)
    out = np.empty(self.batch_size, np.int64)
    for e in np.unique(epochs):
      mask = epochs == e
      out[mask] = self.permutation(int(e))[places[mask]]
    return out

  # --- resume --------------------------------------------------------------------------------
  def state(self, step: int) -> dict[str, int]:
    """JSON-serialisable position before ``step``, for the checkpoint metadata."""
    pos = self.position(step)
    return {"step": int(step), "epoch": pos.epoch, "index": pos.index, "seed": int(self.seed),
            "num_examples": self.num_examples, "batch_size": self.batch_size}

  def restore(self, state: Mapping[str, Any], step: int | None = None) -> None:
    """Makes the batch of ``step`` (default ``state["step"]``) start at the saved position.

    Raises:
      KeyError: a key missing from ``state``.
      ValueError: the state belongs to a dataset of another size or seed (names both values).
    """
    for key in ("step", "epoch", "index", "seed", "num_examples"):
      if key not in state:
        raise KeyError(f"loader state lacks {key!r} (has {sorted(state)})")
    for key, mine in (("num_examples", self.num_examples), ("seed", self.seed)):
      if int(state[key]) != mine:
        raise ValueError(f"loader state has {key} = {state[key]}, this loader {mine}; the saved "
                         "order cannot be continued on other data")
    if not 0 <= int(state["index"]) < self.num_examples:
      raise ValueError(f"loader state index {state['index']} outside [0, {self.num_examples})")
    self._drop_prefetched()
    self._anchor_step = int(state["step"] if step is None else step)
    self._anchor_sample = int(state["epoch"]) * self.num_examples + int(state["index"])

  # --- batches -------------------------------------------------------------------------------
  def _stack(self, index: np.ndarray) -> dict[str, np.ndarray]:
    examples = [self.source.example(int(i)) for i in index]
    return {k: np.stack([np.asarray(e[k]) for e in examples]) for k in self.example_shapes}

  def host_batch(self, step: int) -> dict[str, np.ndarray]:
    """The whole global batch of ``step`` as host NumPy arrays [B, ...]."""
    return self._stack(self.indices(step))

  def global_batch(self, step: int) -> dict[str, jax.Array]:
    """The batch of ``step`` as global ``jax.Array``s; this process reads only its rows."""
    if self.shardings is None:
      raise ValueError("EpochLoader.global_batch needs a mesh")
    index = self.indices(step)
    rows: set[int] = set()
    for k, sharding in self.shardings.items():
      shape = (self.batch_size,) + self.example_shapes[k]
      for idx in sharding.addressable_devices_indices_map(shape).values():
        rows.update(range(self.batch_size)[idx[0]] if idx else range(self.batch_size))
    rows_sorted = sorted(rows)
    local = self._stack(index[rows_sorted])
    where = {r: n for n, r in enumerate(rows_sorted)}
    out = {}
    for k, sharding in self.shardings.items():
      shape = (self.batch_size,) + self.example_shapes[k]

      def callback(idx, k=k):
        idx = tuple(idx) if idx else (slice(None),)
        picked = local[k][[where[r] for r in range(self.batch_size)[idx[0]]]]
        return picked[(slice(None),) + idx[1:]]

      out[k] = jax.make_array_from_callback(shape, sharding, callback)
    return out

  def _make(self, step: int):
    return self.global_batch(step) if self.shardings is not None else self.host_batch(step)

  def _drop_prefetched(self) -> None:
    for f in self._futures.values():
      f.cancel()
    self._futures = {}

  def batch(self, step: int):
    """The batch of ``step`` (global arrays with a mesh, else NumPy); prefetches the next ones."""
    step = int(step)
    if self._pool is None:
      return self._make(step)
    wanted = range(step, step + self.prefetch + 1)
    for s in list(self._futures):
      if s not in wanted:
        self._futures.pop(s).cancel()
    for s in wanted:
      if s not in self._futures:
        self._futures[s] = self._pool.submit(self._make, s)
    return self._futures.pop(step).result()

  def close(self) -> None:
    """Stops the prefetch thread."""
    self._drop_prefetched()
    if self._pool is not None:
      self._pool.shutdown(wait=True)
      self._pool = None

  def __enter__(self) -> "EpochLoader":
    return self

  def __exit__(self, *exc) -> None:
    self.close()
