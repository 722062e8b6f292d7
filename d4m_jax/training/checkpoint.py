"""Train-state checkpoints over orbax ``CheckpointManager``, plus the finite-metrics guard.

Each step directory holds two items written together: ``state`` (any pytree of
arrays, ``nnx.State`` included, via ``StandardSave``) and ``meta`` (a JSON dict
with at least ``step`` and ``config``).

**Atomicity.** orbax writes a step into ``<dir>/<step>.orbax-checkpoint-tmp``,
writes ``commit_success.txt`` there, and only then renames the directory to
``<dir>/<step>``; steps are discovered by listing finished directories, so a
save that fails or is killed at any point before the rename leaves no visible
step and the previous checkpoint stays the latest. The tests kill a process
inside the commit (all data written, rename not done) and check that reopening
the directory still reports and restores the previous step, and that the same
step can then be saved again. Keep-N deletion runs only after a newer save has
committed, so it never removes the last good checkpoint either.

**Async.** Saves are asynchronous: ``save`` returns once the arrays are copied
off the devices and the write continues in a background thread. A background
failure is raised by the next ``save`` or by ``wait_until_finished``; reads
(``restore``, ``latest_step``, ...) wait for in-flight saves first, and
``close`` (or leaving the ``with`` block) waits before returning.

**Restore onto a new topology.** ``restore`` takes an abstract target whose
leaves are ``jax.ShapeDtypeStruct`` with ``.sharding`` (or concrete arrays,
whose sharding is used); orbax reads each shard straight onto the target
devices, so the mesh may differ from the one that saved. The stored tree is
compared with the target first and every missing, unexpected or reshaped leaf
is reported by key path. Dtypes may differ (orbax casts on read).
"""

from __future__ import annotations

import json
import os
from typing import Any, Mapping

import jax
import numpy as np
import orbax.checkpoint as ocp

STATE_ITEM = "state"
META_ITEM = "meta"
_MAX_LISTED = 20


class NonFiniteError(FloatingPointError):
  """A logged metric is NaN or infinite; training must not save or continue.

  Attributes:
    step: the step whose metrics were checked.
    names: the non-finite metric names.
    last_good_step: the latest committed checkpoint step, or None.
  """

  def __init__(self, message: str, step: int, names: list[str], last_good_step: int | None):
    super().__init__(message)
    self.step = step
    self.names = names
    self.last_good_step = last_good_step


def _find_nonfinite(metrics: Mapping[str, Any]) -> list[tuple[str, Any]]:
  host = jax.device_get(dict(metrics))  # Sorted by key; report in the caller's order.
  bad = []
  for name in metrics:
    value = host[name]
    if isinstance(value, str):
      continue
    arr = np.asarray(value)
    if arr.dtype.kind not in "fc":  # ints / bools are always finite.
      continue
    if not np.all(np.isfinite(arr)):
      n_bad = int(np.sum(~np.isfinite(arr)))
      shown = arr.item() if arr.size == 1 else f"{n_bad} of {arr.size} entries"
      bad.append((name, shown))
  return bad


def _nonfinite_error(
  bad: list[tuple[str, Any]], step: int, last_good_step: int | None
) -> NonFiniteError:
  where = "none saved yet" if last_good_step is None else f"step {last_good_step}"
  listed = ", ".join(f"{n}={v}" for n, v in bad)
  return NonFiniteError(
    f"non-finite metric(s) at step {step}: {listed}; last good checkpoint: {where}",
    step=step,
    names=[n for n, _ in bad],
    last_good_step=last_good_step,
  )


def check_finite(metrics: Mapping[str, Any], step: int, last_good_step: int | None = None) -> None:
  """Raises ``NonFiniteError`` if any floating metric has a NaN / inf entry.

  Fetches the values to the host (one device sync). Non-float values (ints,
  bools, strings) are skipped.

  Args:
    metrics: name -> scalar or array (jax or NumPy).
    step: the step the metrics belong to (for the message).
    last_good_step: the checkpoint to resume from, named in the message.

  Raises:
    NonFiniteError: naming each bad metric and its value, the step and the last
      good checkpoint step.
  """
  bad = _find_nonfinite(metrics)
  if bad:
    raise _nonfinite_error(bad, step, last_good_step)


def _key_str(key: Any) -> str:
  for attr in ("key", "name", "idx"):
    if hasattr(key, attr):
      return str(getattr(key, attr))
  return str(key)


def _flat_by_path(tree: Any) -> dict[tuple[str, ...], Any]:
  # orbax stores containers as nested dicts / lists keyed by field name or index;
  # stringifying each key entry makes a NamedTuple field, an nnx.State attribute
  # and a dict key of the same name compare equal.
  leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
  return {tuple(_key_str(k) for k in path): leaf for path, leaf in leaves}


def _to_target(path: tuple, leaf: Any) -> jax.ShapeDtypeStruct:
  name = jax.tree_util.keystr(path)
  if isinstance(leaf, jax.Array):
    return jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=leaf.sharding)
  if isinstance(leaf, jax.ShapeDtypeStruct):
    if leaf.sharding is None:
      raise ValueError(
        f"restore target leaf {name} (shape {leaf.shape}) has no .sharding; build the target with "
        "jax.ShapeDtypeStruct(shape, dtype, sharding=NamedSharding(mesh, spec))"
      )
    return leaf
  raise TypeError(
    f"restore target leaf {name} is a {type(leaf).__name__}; "
    "expected jax.ShapeDtypeStruct or jax.Array"
  )


class CheckpointManager:
  """Keep-N, interval-gated, async train-state checkpoints in one directory.

  Example:
    with CheckpointManager(workdir / "ckpt", max_to_keep=3, save_interval_steps=500) as ckpt:
      if ckpt.latest_step() is not None:
        state = ckpt.restore(ckpt.latest_step(), abstract_state)
      ...
      ckpt.save(step, state, config=dataclasses.asdict(cfg))
  """

  def __init__(
    self,
    directory: str | os.PathLike,
    *,
    max_to_keep: int | None = 3,
    save_interval_steps: int = 1,
    keep_period: int | None = None,
    async_save: bool = True,
  ):
    """Opens (creating if needed) a checkpoint directory.

    Args:
      directory: where step directories live; must be absolute or is made so.
      max_to_keep: keep the newest N committed steps (None keeps all).
      save_interval_steps: ``save`` writes only on multiples of this (unless
        ``force``).
      keep_period: additionally keep every step that is a multiple of this.
      async_save: write in a background thread.
    """
    if max_to_keep is not None and max_to_keep < 1:
      raise ValueError(f"CheckpointManager: max_to_keep must be >= 1 or None, got {max_to_keep}")
    if save_interval_steps < 1:
      raise ValueError(
        f"CheckpointManager: save_interval_steps must be >= 1, got {save_interval_steps}"
      )
    self._directory = os.path.abspath(os.fspath(directory))
    self._interval = int(save_interval_steps)
    options = ocp.CheckpointManagerOptions(
      max_to_keep=max_to_keep,
      # The interval is applied in `save`: orbax's own policy also saves the
      # first step of every fresh run, which would break "multiples only".
      save_interval_steps=1,
      keep_period=keep_period,
      enable_async_checkpointing=async_save,
      # Deletes tmp dirs of interrupted saves left by an earlier process (in
      # the background, finished before this manager's first save).
      cleanup_tmp_directories=True,
      create=True,
    )
    # Explicit handlers (rather than item_names) so a freshly opened manager can
    # read a step's tree metadata before any restore registers them.
    handlers = {STATE_ITEM: ocp.StandardCheckpointHandler(), META_ITEM: ocp.JsonCheckpointHandler()}
    self._mngr = ocp.CheckpointManager(self._directory, options=options, item_handlers=handlers)

  @property
  def directory(self) -> str:
    return self._directory

  def should_save(self, step: int) -> bool:
    """Whether ``save(step, ...)`` would write: an interval multiple newer than the latest."""
    return step % self._interval == 0 and self._mngr.should_save(step)

  def save(
    self,
    step: int,
    state: Any,
    *,
    config: Mapping[str, Any] | None = None,
    metadata: Mapping[str, Any] | None = None,
    force: bool = False,
  ) -> bool:
    """Starts saving ``state`` as ``step`` if the interval allows (or ``force``).

    The caller must pass only finite states (``check_finite`` on the step's
    metrics first): a saved checkpoint is what resumption trusts.

    Args:
      step: the checkpoint step, by convention the number of optimizer steps
        completed (upstream's iteration after its increment).
      state: pytree of arrays (``nnx.State``, optax states, dicts, ...).
      config: JSON-serialisable config dict stored under ``meta["config"]``.
      metadata: further JSON-serialisable entries merged into ``meta``.
      force: save even off the interval.

    Returns:
      Whether a save was started.

    Raises:
      TypeError: ``config`` / ``metadata`` is not JSON-serialisable (names the key).
      ValueError: ``metadata`` sets "step" or "config".
      Exception: a failure of the previous background save.
    """
    reserved = {"step", "config"} & set(metadata or {})
    if reserved:
      raise ValueError(f"checkpoint metadata may not set reserved keys {sorted(reserved)}")
    meta = {"step": int(step), "config": dict(config or {})}
    meta.update(dict(metadata or {}))
    for key, value in meta.items():
      try:
        json.dumps(value)
      except (TypeError, ValueError) as e:
        raise TypeError(f"checkpoint metadata entry {key!r} is not JSON-serialisable: {e}") from e
    if not force and not self.should_save(step):
      return False
    return self._mngr.save(
      int(step),
      args=ocp.args.Composite(
        **{STATE_ITEM: ocp.args.StandardSave(state), META_ITEM: ocp.args.JsonSave(meta)}
      ),
      force=force,
    )

  def wait_until_finished(self) -> None:
    """Blocks until in-flight saves commit; raises a background save's error."""
    self._mngr.wait_until_finished()

  def all_steps(self) -> list[int]:
    """Committed steps, ascending (waits for in-flight saves)."""
    self.wait_until_finished()
    self._mngr.reload()
    return sorted(self._mngr.all_steps())

  def latest_step(self) -> int | None:
    """The newest committed step, or None (waits for in-flight saves)."""
    steps = self.all_steps()
    return steps[-1] if steps else None

  def _require_step(self, step: int | None) -> int:
    steps = self.all_steps()
    if step is None:
      if not steps:
        raise FileNotFoundError(f"no checkpoint in {self._directory}")
      return steps[-1]
    if step not in steps:
      raise FileNotFoundError(
        f"no checkpoint for step {step} in {self._directory}; available: {steps}"
      )
    return step

  def restore(self, step: int | None, target: Any) -> Any:
    """Restores the state of ``step`` (None: latest) onto ``target``'s shardings.

    Args:
      step: the step to read, or None for the latest.
      target: the abstract state, a pytree with the saved structure whose
        leaves are ``jax.ShapeDtypeStruct`` with ``.sharding`` (or arrays).
        Typically ``jax.eval_shape(init)`` with shardings attached. Its
        container types (e.g. ``nnx.State``) are reproduced.

    Returns:
      The state, structured like ``target``, each leaf a ``jax.Array`` with
      the target's shape, dtype and sharding.

    Raises:
      FileNotFoundError: no such step.
      ValueError: the stored tree does not match ``target`` (lists each key
        path that is missing / unexpected / of another shape), or a target
        leaf lacks a sharding.
    """
    step = self._require_step(step)
    target = jax.tree_util.tree_map_with_path(_to_target, target)
    self._check_matches(step, target)
    restored = self._mngr.restore(
      step, args=ocp.args.Composite(**{STATE_ITEM: ocp.args.StandardRestore(target)})
    )
    return restored[STATE_ITEM]

  def restore_metadata(self, step: int | None = None) -> dict[str, Any]:
    """The JSON metadata of ``step`` (None: latest): ``{"step", "config", ...}``."""
    step = self._require_step(step)
    args = ocp.args.Composite(**{META_ITEM: ocp.args.JsonRestore()})
    restored = self._mngr.restore(step, args=args)
    return dict(restored[META_ITEM])

  def _check_matches(self, step: int, target: Any) -> None:
    stored_md = self._mngr.item_metadata(step)[STATE_ITEM]
    if stored_md is None:
      raise FileNotFoundError(
        f"checkpoint {self._directory}/{step} has no readable {STATE_ITEM!r} item"
      )
    stored = _flat_by_path(getattr(stored_md, "tree", stored_md))
    wanted = _flat_by_path(target)
    problems = []
    for path in sorted(set(wanted) - set(stored)):
      target_shape = tuple(wanted[path].shape)
      problems.append(f"  missing in checkpoint: {'.'.join(path)} (target shape {target_shape})")
    for path in sorted(set(stored) - set(wanted)):
      shape = getattr(stored[path], "shape", None)
      problems.append(f"  not in target: {'.'.join(path)} (stored shape {shape})")
    for path in sorted(set(stored) & set(wanted)):
      stored_shape = getattr(stored[path], "shape", None)
      target_shape = tuple(wanted[path].shape)
      if stored_shape is not None and tuple(stored_shape) != target_shape:
        name = ".".join(path)
        problems.append(
          f"  shape mismatch at {name}: stored {tuple(stored_shape)}, target {target_shape}"
        )
    if problems:
      more = len(problems) - _MAX_LISTED
      listed = problems[:_MAX_LISTED] + ([f"  ... and {more} more"] if more > 0 else [])
      raise ValueError(
        f"checkpoint {self._directory}/{step} ({STATE_ITEM!r}) does not match the restore target:\n"
        + "\n".join(listed)
      )

  def check_finite(self, metrics: Mapping[str, Any], step: int) -> None:
    """``check_finite`` naming this directory's latest committed step.

    The latest step is looked up only on failure (it waits for saves).
    """
    bad = _find_nonfinite(metrics)
    if bad:
      raise _nonfinite_error(bad, step, self.latest_step())

  def close(self) -> None:
    """Waits for in-flight saves (raising their errors) and releases orbax's threads."""
    try:
      self._mngr.wait_until_finished()
    finally:
      self._mngr.close()

  def __enter__(self) -> "CheckpointManager":
    return self

  def __exit__(self, *exc) -> None:
    self.close()
