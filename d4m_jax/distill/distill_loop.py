"""The distillation loop: resume, compile once, step, log, guard, checkpoint.

The world-model ``trainer.train`` is built around ``TrainState`` and a two-argument step; the
distillation step also reads the frozen teacher, so this loop is its counterpart with the same
conventions: a checkpoint already in ``workdir/ckpt`` resumes automatically (the generator,
heads, both optimizer states and the EMA; the teacher is not saved, it is an input), metrics are
pulled every ``log_every`` steps and checked finite before any save (``NonFiniteError``
otherwise), and TensorBoard scalars go to ``workdir/tb``.
"""

from __future__ import annotations

import os
import time
from typing import Any, Callable, Mapping

import jax
from absl import logging

from d4m_jax import sharding as shd
from d4m_jax.distill import distill_state as dst
from d4m_jax.distill import distill_step as dstep
from d4m_jax.training import checkpoint as ckpt_lib
from d4m_jax.training import metrics_writer
from d4m_jax.training import train_step as step_lib
from d4m_jax.training import trainer

CONSOLE_KEYS = ("distill/g_adv", "distill/g_rec", "distill/da_rec", "distill/d_loss", "d/acc",
                "g/grad_norm", "d/grad_norm")


def distill(
  *,
  workdir: str | os.PathLike,
  config: trainer.TrainerConfig,
  mesh,
  rules: shd.Rules,
  teacher_params,
  teacher_shardings,
  init_fn: Callable[[jax.Array, Any], dst.DistillState],
  g_optimizer,
  d_optimizer,
  step_fn,
  dataset: trainer.Dataset,
  batch_logical: Mapping[str, tuple],
  config_dict: Mapping[str, Any] | None = None,
  log_fn: Callable[[str], None] | None = None,
  progress: bool = True,
) -> tuple[dst.DistillState, dict[str, float]]:
  """Runs (or resumes) distillation until ``config.num_steps``.

  Args:
    workdir: run directory (``ckpt/``, ``tb/``).
    config: loop settings (``eval_every`` is not used).
    mesh, rules: device mesh and logical rules.
    teacher_params, teacher_shardings: the frozen teacher on the mesh, and its shardings.
    init_fn: ``distill_state.make_init_fn`` result.
    g_optimizer, d_optimizer: the optimizers inside ``init_fn`` / ``step_fn``.
    step_fn: ``distill_step.make_distill_step`` result.
    dataset: deterministic ``batch(step)`` source.
    batch_logical: logical axes per batch entry.
    config_dict: JSON-serialisable experiment config stored with each checkpoint.
    log_fn: progress-line sink (default absl logging).
    progress: show a tqdm bar.

  Returns:
    ``(final state, last logged metrics + "step")``.

  Raises:
    ckpt_lib.NonFiniteError: a loss or the generator's parameters became non-finite.
  """
  from tqdm import tqdm  # pylint: disable=import-outside-toplevel

  workdir = os.path.abspath(os.fspath(workdir))
  log = log_fn or logging.info
  rng = jax.random.key(config.seed)
  ckpt = ckpt_lib.CheckpointManager(
    os.path.join(workdir, "ckpt"), max_to_keep=config.keep_checkpoints,
    save_interval_steps=max(config.save_every, 1), async_save=config.async_checkpointing)
  latest = ckpt.latest_step()
  if latest is not None:
    # Restore straight into the shardings: no initialiser to compile and run.
    shardings, abstract = dst.abstract_distill_state(init_fn, teacher_params, g_optimizer,
                                                     d_optimizer, rng, mesh, rules)
    state = ckpt.restore(latest, abstract)
    log(f"resumed distillation from {ckpt.directory} at step {latest}")
  else:
    state, shardings, _ = dst.create_distill_state(
      init_fn, teacher_params, teacher_shardings, g_optimizer, d_optimizer, rng, mesh, rules)
  start = int(jax.device_get(state.step))
  last: dict[str, float] = {"step": start}
  if start >= config.num_steps:
    ckpt.close()
    return state, last

  first = dataset.batch(start)
  b_shardings = step_lib.batch_sharding(batch_logical, mesh, rules,
                                        {k: v.shape for k, v in first.items()})
  jitted = dstep.jit_distill_step(step_fn, shardings, teacher_shardings, b_shardings, mesh, rules)
  t0 = time.perf_counter()
  compiled = jitted.lower(state, teacher_params, trainer.to_global(first, b_shardings),
                          rng).compile()
  log(f"compiled distillation step in {time.perf_counter() - t0:.1f}s")
  writer = metrics_writer.MetricsWriter(os.path.join(workdir, "tb"), total_steps=config.num_steps,
                                        log_fn=log, console_keys=CONSOLE_KEYS)
  last_good = latest
  bar = tqdm(total=config.num_steps, initial=start, desc="distill", disable=not progress,
             dynamic_ncols=True)
  try:
    for step in range(start, config.num_steps):
      batch = first if step == start else dataset.batch(step)
      state, metrics = compiled(state, teacher_params, trainer.to_global(batch, b_shardings), rng)
      done = step + 1
      bar.update(1)
      is_last = done == config.num_steps
      save_now = is_last or (config.save_every and done % config.save_every == 0)
      if done % config.log_every == 0 or save_now or step == start:
        host = {k: float(v) for k, v in jax.device_get(metrics).items()}
        ckpt_lib.check_finite(host, done, last_good)
        writer.write(done, host)
        bar.set_postfix({k.split("/")[-1]: f"{host[k]:.3g}" for k in CONSOLE_KEYS[:5]
                         if k in host})
        last = dict(host, step=done)
      if save_now:
        ckpt.save(done, state, config=config_dict, force=is_last)
        last_good = done
  finally:
    bar.close()
    ckpt.close()
    writer.close()
  return state, last
