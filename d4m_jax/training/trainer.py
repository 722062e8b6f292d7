"""The training loop: resume, compile once, step, log, guard, checkpoint.

Order of precedence at start-up (big_vision style): a checkpoint already in ``workdir`` (automatic
resume), else ``init_params_from`` (parameters only, e.g. a pretrained or exported DiT), else a
fresh initialisation. The state is restored straight onto the current mesh.

Guard: metrics are pulled to the host every ``log_every`` steps and before every save. A
non-finite loss or parameter norm stops training with ``NonFiniteError``; since only states whose
metrics were checked finite are saved, the last checkpoint on disk stays the last good one.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, Callable, Mapping, Protocol

import jax
import numpy as np
from absl import logging

from d4m_jax import sharding as shd
from d4m_jax.training import checkpoint as ckpt_lib
from d4m_jax.training import metrics_writer
from d4m_jax.training import train_state as ts_lib
from d4m_jax.training import train_step as step_lib


class Dataset(Protocol):
  """Anything with a deterministic ``batch(step) -> {name: global NumPy array}``."""

  def batch(self, step: int) -> Mapping[str, np.ndarray]: ...


@dataclasses.dataclass(frozen=True)
class TrainerConfig:
  """Loop settings.

  Attributes:
    num_steps: total optimizer steps (a resumed run continues up to this).
    log_every: host sync + console/TensorBoard interval.
    save_every: checkpoint interval (0 disables intermediate saves; the final step is saved).
    keep_checkpoints: how many checkpoints to keep.
    async_checkpointing: write checkpoints in the background.
    seed: model-init and per-step noise seed.
    eval_every: interval of the deterministic eval loss (0 disables it).
  """

  num_steps: int = 100
  log_every: int = 10
  save_every: int = 50
  keep_checkpoints: int = 3
  async_checkpointing: bool = True
  seed: int = 0
  eval_every: int = 0


def to_global(batch: Mapping[str, np.ndarray], shardings: Mapping[str, Any]) -> dict[str, jax.Array]:
  """Places a batch on the mesh.

  Host arrays are the *global* batch (every process computes the same one, as the ``batch(step)``
  sources do); each process copies only the blocks its own devices hold. Slicing by index rather
  than splitting rows per process keeps this right when a process holds part of a row (one
  process per GPU with context parallelism) or a replicated batch.
  """
  out = {}
  for k, v in batch.items():
    sharding = shardings[k]
    if isinstance(v, jax.Array):  # already a global array (d4m_jax.data.loader.EpochLoader)
      out[k] = v if v.sharding == sharding else jax.device_put(v, sharding)
    elif jax.process_count() == 1:
      out[k] = jax.device_put(v, sharding)
    else:
      v = np.asarray(v)
      out[k] = jax.make_array_from_callback(v.shape, sharding, lambda idx, v=v: v[idx])
  return out


def train(
  *,
  workdir: str | os.PathLike,
  config: TrainerConfig,
  mesh,
  rules: shd.Rules,
  init_fn: Callable[[jax.Array], ts_lib.TrainState],
  optimizer,
  step_fn,
  dataset: Dataset,
  batch_logical: Mapping[str, tuple],
  config_dict: Mapping[str, Any] | None = None,
  init_params_from: Callable[[Any], Any] | None = None,
  eval_fn: Callable[[Any, Mapping[str, jax.Array]], dict] | None = None,
  eval_batch: Mapping[str, np.ndarray] | None = None,
  log_fn: Callable[[str], None] | None = None,
) -> dict[str, float]:
  """Runs (or resumes) training until ``config.num_steps``.

  Args:
    workdir: run directory (checkpoints in ``ckpt/``, TensorBoard events in ``tb/``).
    config: loop settings.
    mesh: device mesh; rules: logical -> mesh axis rules.
    init_fn: pure ``rng -> TrainState`` (``train_state.make_init_fn``).
    optimizer: the optax transformation inside ``init_fn`` / ``step_fn``.
    step_fn: pure train step (``train_step.make_train_step``).
    dataset: deterministic batches by step.
    batch_logical: logical axes per batch entry, e.g. ``{"latent": (BATCH, TIME)}``.
    config_dict: JSON-serialisable experiment config stored with each checkpoint.
    init_params_from: optional ``abstract_params -> params`` used when no checkpoint exists.
    eval_fn: optional pure ``(params, batch) -> metrics`` run every ``eval_every`` steps (and at
      the start and end) on ``eval_batch``; its metrics join the logged ones.
    eval_batch: the fixed host batch for ``eval_fn``.
    log_fn: progress-line sink (default absl logging).

  Returns:
    The last logged metrics as Python floats (plus ``"step"``).

  Raises:
    ckpt_lib.NonFiniteError: the loss or parameters became non-finite.
  """
  workdir = os.path.abspath(os.fspath(workdir))
  log = log_fn or logging.info
  rng = jax.random.key(config.seed)
  ckpt = ckpt_lib.CheckpointManager(
    os.path.join(workdir, "ckpt"),
    max_to_keep=config.keep_checkpoints,
    save_interval_steps=max(config.save_every, 1),
    async_save=config.async_checkpointing,
  )
  latest = ckpt.latest_step()
  if latest is not None:
    # Restore straight into the shardings: no initialiser to compile and run.
    shardings, abstract = ts_lib.abstract_train_state(init_fn, optimizer, rng, mesh, rules)
    state = ckpt.restore(latest, abstract)
    data_state = ckpt.restore_metadata(latest).get("data")
    if data_state is not None and hasattr(dataset, "restore"):
      dataset.restore(data_state, latest)  # continue the saved epoch order exactly
    log(f"resumed from {ckpt.directory} at step {latest}")
  else:
    state, shardings, abstract = ts_lib.create_train_state(init_fn, optimizer, rng, mesh, rules)
    if init_params_from is not None:
      params = init_params_from(abstract.params)
      state = state.replace(params=jax.device_put(params, shardings.params))
      if state.ema is not None:
        state = state.replace(ema=jax.device_put(params, shardings.ema))
      log("initialised parameters from init_params_from")
  start = int(jax.device_get(state.step))
  if start >= config.num_steps:  # a finished run: no step to compile
    log(f"already at step {start} of {config.num_steps}: nothing to train")
    ckpt.close()
    return {"step": start}

  first = dataset.batch(start)
  b_shardings = step_lib.batch_sharding(
    batch_logical, mesh, rules, {k: v.shape for k, v in first.items()}
  )
  jitted = step_lib.jit_train_step(step_fn, shardings, b_shardings, mesh, rules)
  t0 = time.perf_counter()
  compiled = jitted.lower(state, to_global(first, b_shardings), rng).compile()
  mem = compiled.memory_analysis()
  log(
    f"compiled train step in {time.perf_counter() - t0:.1f}s"
    + (f"; temp {mem.temp_size_in_bytes / 2**20:.1f} MiB, args {mem.argument_size_in_bytes / 2**20:.1f} MiB"
       if mem is not None else "")
  )

  run_eval = None
  if eval_fn is not None and config.eval_every:
    if eval_batch is None:
      raise ValueError("train: eval_fn needs eval_batch")
    e_shardings = step_lib.batch_sharding(
      batch_logical, mesh, rules, {k: v.shape for k, v in eval_batch.items()}
    )
    e_batch = to_global(eval_batch, e_shardings)

    @jax.jit
    def run_eval(params):
      with shd.use_mesh(mesh, rules):
        return eval_fn(params, e_batch)

  writer = metrics_writer.MetricsWriter(
    os.path.join(workdir, "tb"),
    total_steps=config.num_steps,
    log_fn=log,
    console_keys=metrics_writer.DEFAULT_CONSOLE_KEYS + ("eval/loss",),
  )
  last: dict[str, float] = {}
  last_good = latest
  batch = first
  try:
    for step in range(start, config.num_steps):
      if step != start:
        batch = dataset.batch(step)
      state, metrics = compiled(state, to_global(batch, b_shardings), rng)
      done = step + 1
      is_last = done == config.num_steps
      save_now = is_last or (config.save_every and done % config.save_every == 0)
      if done % config.log_every == 0 or save_now or step == start:
        if run_eval is not None and (done % config.eval_every == 0 or is_last or step == start):
          metrics = dict(metrics, **run_eval(state.params))
        host = {k: float(v) for k, v in jax.device_get(metrics).items()}
        # The parameter norm certifies the state we might save is finite.
        ckpt_lib.check_finite(host, done, last_good)
        writer.write(done, host)
        last = dict(host, step=done)
      if save_now:
        data_state = {"data": dataset.state(done)} if hasattr(dataset, "state") else None
        ckpt.save(done, state, config=config_dict, metadata=data_state, force=is_last)
        last_good = done
  finally:
    ckpt.close()
    writer.close()
  return last
