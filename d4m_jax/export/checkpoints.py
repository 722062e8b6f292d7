"""Orbax checkpoints on the interop boundary: read weights out of training runs, write imports.

Training checkpoints (``d4m_jax.training.checkpoint.CheckpointManager``) hold a ``TrainState``
(``step``, ``params``, ``opt_state``, ``ema``) and JSON metadata whose ``config`` is the
experiment config (``config.model.preset`` / ``config.model.overrides``). ``read_weights``
restores only the ``params`` or ``ema`` subtree, as host NumPy arrays, so exporting a 2B run
never loads the optimizer moments.

An imported checkpoint is a ``CheckpointManager`` directory with one step whose state is
``{"params": nnx.State}`` and whose ``config.model`` names the preset, so ``read_weights`` can
export it again and ``restore_params`` can restore it straight onto a training mesh (it is what
``trainer.train(init_params_from=...)`` takes).
"""

from __future__ import annotations

import os
from typing import Any, Mapping

import jax
import numpy as np
import orbax.checkpoint as ocp
from absl import logging
from flax import nnx

from d4m_jax.export import families
from d4m_jax.training import checkpoint as ckpt_lib

# Parameter copies, in the order picked by default: a training state's, then the generator's of a
# distillation state (``d4m_jax.distill.distill_state.DistillState``).
WEIGHTS = ("ema", "params", "g_ema", "g_params")
IMPORTED_KIND = "imported"  # meta["kind"] of checkpoints written by ``write_params``


def resolve_directory(directory: str | os.PathLike) -> str:
  """The checkpoint directory: ``directory`` itself, or its ``ckpt/`` (a run's workdir).

  Raises:
    FileNotFoundError: neither holds a committed step.
  """
  directory = os.path.abspath(os.fspath(directory))
  for candidate in (directory, os.path.join(directory, "ckpt")):
    if os.path.isdir(candidate) and any(n.isdigit() for n in os.listdir(candidate)):
      return candidate
  raise FileNotFoundError(f"no checkpoint steps in {directory} (nor in {directory}/ckpt)")


def config_from_meta(
  family: families.ModelFamily, meta_config: Mapping[str, Any], preset: str | None = None
) -> tuple[Any, str]:
  """(model config, preset) from a checkpoint's ``meta["config"]``; ``preset`` overrides it.

  Raises:
    ValueError: neither the metadata nor ``preset`` names a preset.
  """
  # A distillation run records its DiT under config.teacher.model (the student shares it).
  model = dict(meta_config.get("model") or (meta_config.get("teacher") or {}).get("model") or {})
  preset = preset or model.get("preset")
  if not preset:
    raise ValueError("the checkpoint metadata has no config.model.preset; pass --preset")
  # ConfigDict overrides use "" for "leave the default" (experiments/adapt.py).
  overrides = {k: v for k, v in (model.get("overrides") or {}).items() if v != ""}
  return family.make_config(preset, overrides), preset


def _stored_tree(step_dir: str) -> dict:
  absl_level = logging.get_verbosity()
  logging.set_verbosity(logging.ERROR)  # orbax warns that item directories lack step metadata
  try:
    meta = ocp.PyTreeCheckpointer().metadata(os.path.join(step_dir, ckpt_lib.STATE_ITEM))
  finally:
    logging.set_verbosity(absl_level)
  return meta.item_metadata.tree


def _check_stored(stored: Any, abstract: Any, where: str, what: str) -> None:
  # The same key-path flattening CheckpointManager.restore compares with, so names agree.
  got = {k: tuple(getattr(v, "shape", ())) for k, v in ckpt_lib._flat_by_path(stored).items()}
  want = {k: tuple(v.shape) for k, v in ckpt_lib._flat_by_path(abstract).items()}
  problems = [f"  missing: {'.'.join(k)} (expected shape {s})" for k, s in want.items()
              if k not in got]
  problems += [f"  unexpected: {'.'.join(k)} (shape {got[k]})" for k in got if k not in want]
  problems += [f"  shape mismatch: {'.'.join(k)}: stored {got[k]}, expected {s}"
               for k, s in want.items() if k in got and got[k] != s]
  if problems:
    raise ValueError(
      f"{where} does not match {what}: {len(problems)} problem(s)\n"
      + "\n".join(problems)
    )


def read_weights(
  directory: str | os.PathLike,
  family: families.ModelFamily,
  *,
  step: int | None = None,
  weights: str | None = None,
  preset: str | None = None,
) -> tuple[nnx.State, Any, dict[str, Any]]:
  """Restores one parameter copy of a checkpoint as host NumPy arrays.

  Args:
    directory: a checkpoint directory or a run workdir (with ``ckpt/``).
    family: the model family stored there.
    step: the step to read (default: the latest).
    weights: ``"ema"``, ``"params"``, ``"g_ema"``, ``"g_params"`` (a distilled student), or
      None: the first of those the checkpoint has.
    preset: overrides the preset recorded in the checkpoint.

  Returns:
    ``(params, config, info)``: an ``nnx.State`` of NumPy arrays, the model config, and
    ``{"checkpoint", "step", "weights", "preset"}``.

  Raises:
    FileNotFoundError: no checkpoint / no such step.
    ValueError: the requested copy is absent, or the stored shapes differ from the config.
  """
  directory = resolve_directory(directory)
  with ckpt_lib.CheckpointManager(directory, async_save=False) as mngr:
    meta = mngr.restore_metadata(step)
  cfg, preset = config_from_meta(family, meta.get("config") or {}, preset)
  params, info = read_param_tree(directory, family.abstract_params(cfg), step=int(meta["step"]),
                                 weights=weights, what=f"preset {preset!r}")
  return params, cfg, dict(info, preset=preset)


def read_param_tree(
  directory: str | os.PathLike,
  abstract: Any,
  *,
  step: int | None = None,
  weights: str | None = None,
  what: str = "the model",
) -> tuple[Any, dict[str, Any]]:
  """One parameter copy of a checkpoint, restored onto ``abstract`` as host NumPy arrays.

  The model-agnostic part of ``read_weights`` for callers that know their model's abstract
  parameters already (e.g. the action model, whose config travels in its own model card).

  Args:
    directory: a checkpoint directory or a run workdir (with ``ckpt/``).
    abstract: ``nnx.State`` of ``ShapeDtypeStruct`` (the model's ``init_abstract``).
    step: default the latest.
    weights: one of ``WEIGHTS``, or None for the first the checkpoint has.
    what: how errors name the expected model.

  Returns:
    ``(params, {"checkpoint", "step", "weights"})``.

  Raises:
    FileNotFoundError: no checkpoint / no such step.
    ValueError: the requested copy is absent, or stored shapes differ (every leaf listed).
  """
  directory = resolve_directory(directory)
  if step is None:
    with ckpt_lib.CheckpointManager(directory, async_save=False) as mngr:
      step = int(mngr.restore_metadata(None)["step"])
  stored = _stored_tree(os.path.join(directory, str(step)))
  present = [w for w in WEIGHTS if stored.get(w) is not None]
  if weights is None:
    if not present:
      raise ValueError(f"{directory}/{step}: the state has neither 'ema' nor 'params'")
    weights = present[0]
  elif weights not in present:
    raise ValueError(
      f"{directory}/{step}: no {weights!r} weights in the checkpoint (it has {present or 'none'})"
    )
  _check_stored(stored[weights], abstract, f"{directory}/{step} {weights!r}", what)
  item = {weights: abstract}
  restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), item)
  restored = ocp.PyTreeCheckpointer().restore(
    os.path.join(directory, str(step), ckpt_lib.STATE_ITEM),
    args=ocp.args.PyTreeRestore(item=item, restore_args=restore_args, partial_restore=True),
  )
  return restored[weights], {"checkpoint": directory, "step": step, "weights": weights}


def write_params(
  directory: str | os.PathLike,
  params: nnx.State,
  *,
  family: families.ModelFamily,
  preset: str,
  overrides: Mapping[str, Any] | None = None,
  metadata: Mapping[str, Any] | None = None,
  step: int = 0,
) -> str:
  """Saves ``{"params": params}`` as a one-step checkpoint (synchronously).

  The metadata's ``config.model`` has the experiment-config shape (``preset``, ``overrides``)
  so ``read_weights`` and the training entry points can rebuild the model config.

  Raises:
    FileExistsError: ``directory`` already holds checkpoint steps (never mixed or overwritten).
  """
  directory = os.path.abspath(os.fspath(directory))
  if os.path.isdir(directory) and any(n.isdigit() for n in os.listdir(directory)):
    raise FileExistsError(f"{directory} already holds checkpoint steps; choose a new --out")
  config = {"model": {"name": family.name, "preset": preset, "overrides": dict(overrides or {})}}
  with ckpt_lib.CheckpointManager(directory, max_to_keep=None, async_save=False) as mngr:
    mngr.save(step, {"params": params}, config=config,
              metadata=dict(metadata or {}, kind=IMPORTED_KIND), force=True)
  return directory


def restore_params(directory: str | os.PathLike, abstract_params: Any, step: int | None = None):
  """The ``params`` of an imported checkpoint, restored onto ``abstract_params``' shardings.

  Args:
    directory: written by ``write_params`` (``experiments.import_weights``).
    abstract_params: the target: ``ShapeDtypeStruct`` leaves with ``.sharding`` (e.g. the
      ``params`` of ``train_state.create_train_state``'s abstract state).
    step: default the latest.

  Raises:
    ValueError: the stored parameters do not match the target (every key listed).
  """
  with ckpt_lib.CheckpointManager(resolve_directory(directory), async_save=False) as mngr:
    return mngr.restore(step, {"params": abstract_params})["params"]
