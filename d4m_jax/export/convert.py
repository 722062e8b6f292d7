"""Export our parameters as upstream PyTorch files, and import upstream files as our parameters.

``export_params`` streams a model's parameters into a safetensors file with exactly the upstream
names, shapes and layouts (optionally also a torch ``.pt``), plus a JSON sidecar with the config.
``import_params`` reads a ``.pt`` / ``.safetensors`` / ``.npz`` upstream state dict, checks every
key against the config first (one ``StateDictError`` listing all problems) and returns our
parameters. Both work for any ``families.ModelFamily``. ``export_checkpoint`` and
``import_to_checkpoint`` are the two directions between orbax checkpoints and files that
``experiments.export`` / ``experiments.import_weights`` run.
"""

from __future__ import annotations

import os
from typing import Any, Mapping

import ml_dtypes
import numpy as np
from flax import nnx

from d4m_jax import video_files
from d4m_jax.export import checkpoints, families, tensor_files

DTYPES = {"fp32": np.dtype(np.float32), "bf16": np.dtype(ml_dtypes.bfloat16)}


def sidecar_path(out: str | os.PathLike) -> str:
  """``model.safetensors`` -> ``model.json``."""
  return os.path.splitext(os.fspath(out))[0] + ".json"


def export_params(
  params: Any,
  family: families.ModelFamily,
  cfg: Any,
  out: str | os.PathLike,
  *,
  preset: str,
  dtype: str = "fp32",
  pt: str | os.PathLike | None = None,
  info: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
  """Writes ``params`` in upstream layout: safetensors at ``out``, sidecar, optional ``.pt``.

  Args:
    params: our parameters (``nnx.State`` or pure dict; host or device arrays).
    family: the model family.
    cfg: the model config the params belong to.
    out: the ``.safetensors`` file.
    preset: the preset name recorded in the sidecar.
    dtype: ``"fp32"`` or ``"bf16"`` (round to nearest even, as ``torch.Tensor.bfloat16``).
    pt: also write a plain ``torch.save`` state dict here (needs torch).
    info: extra JSON entries for the sidecar (source checkpoint, step, weights).

  Returns:
    The sidecar's content (also written to ``sidecar_path(out)``).

  Raises:
    ValueError: an unknown dtype or a non-``.safetensors`` ``out``.
    StateDictError: the params do not match ``cfg`` (checked before any file is written).
    ImportError: ``pt`` given but torch is not installed (checked before writing).
  """
  if dtype not in DTYPES:
    raise ValueError(f"export dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
  out = os.path.abspath(os.fspath(out))
  if not out.endswith(".safetensors"):
    raise ValueError(f"--out {out}: the export file must end in .safetensors")
  if pt is not None:
    tensor_files.require_torch()
  np_dtype = DTYPES[dtype]
  shapes = family.upstream_shapes(cfg)
  summary = dict(family.describe(cfg, preset), dtype=dtype, **dict(info or {}))
  specs = {name: (shape, np_dtype) for name, shape in shapes.items()}
  tensor_files.write_safetensors(
    out, specs, family.iter_upstream(params, cfg, np_dtype),
    metadata={"format": "pt", "d4m_model": family.name, "d4m_preset": preset},
  )
  summary["safetensors"] = out
  if pt is not None:
    summary["pt"] = tensor_files.write_torch(pt, family.iter_upstream(params, cfg, np_dtype))
  video_files.write_json(sidecar_path(out), summary)
  return summary


def import_params(
  path: str | os.PathLike,
  family: families.ModelFamily,
  cfg: Any,
  *,
  use_ema: bool | None = None,
  allow_pickle: bool = False,
  keep_file_dtype: bool = False,
) -> nnx.State:
  """Our parameters (``nnx.State`` of NumPy arrays, the config's param dtype) from a file.

  Args:
    path: ``.safetensors``, ``.pt`` / ``.pth`` or ``.npz`` with upstream names.
    family: the model family.
    cfg: the config the file should hold (e.g. the ``cosmos_2b`` preset).
    use_ema: DiT only: True reads ``net_ema.*``, False ``net.*``, None EMA when present.
    allow_pickle: let ``torch.load`` run pickle code (trusted ``.pt`` files only).
    keep_file_dtype: DiT only: keep the file's float dtype when all its parameters share one
      (a bf16 release stays bf16: exact, and half the memory of casting to fp32).

  Raises:
    StateDictError: listing every missing, unexpected and mis-shaped key (buffers such as
      ``pos_embedder.*``, ``accum_*`` and ``*_extra_state`` are ignored for the DiT).
  """
  with tensor_files.StateDictFile(path, allow_pickle=allow_pickle) as f:
    return family.read(f, cfg, use_ema, keep_file_dtype)


def export_checkpoint(
  checkpoint: str | os.PathLike,
  out: str | os.PathLike,
  *,
  model: str = "dit",
  step: int | None = None,
  weights: str | None = None,
  dtype: str = "fp32",
  pt: str | os.PathLike | None = None,
  preset: str | None = None,
) -> dict[str, Any]:
  """Exports one parameter copy of an orbax checkpoint (``checkpoints.read_weights``).

  Args:
    checkpoint: checkpoint directory or run workdir.
    out: the ``.safetensors`` file; the sidecar goes beside it.
    model: the family name (``"dit"``, ``"tokenizer"``).
    step: default the latest.
    weights: ``"ema"``, ``"params"`` or None (EMA when present).
    dtype: ``"fp32"`` or ``"bf16"``.
    pt: optional ``.pt`` output.
    preset: overrides the preset recorded in the checkpoint.

  Returns:
    The sidecar content.
  """
  family = families.get_family(model)
  params, cfg, info = checkpoints.read_weights(
    checkpoint, family, step=step, weights=weights, preset=preset
  )
  return export_params(params, family, cfg, out, preset=info.pop("preset"), dtype=dtype, pt=pt,
                       info=info)


def import_to_checkpoint(
  source: str | os.PathLike,
  out: str | os.PathLike,
  *,
  model: str = "dit",
  preset: str | None = None,
  overrides: Mapping[str, Any] | None = None,
  use_ema: bool | None = None,
  allow_pickle: bool = False,
) -> dict[str, Any]:
  """Imports an upstream file into a new one-step checkpoint (``checkpoints.write_params``).

  Args:
    source: the upstream state dict.
    out: the new checkpoint directory (must not hold steps yet).
    model: the family name.
    preset: the model preset (default: the family's released one, e.g. ``cosmos_2b``).
    overrides: config field overrides (recorded in the checkpoint with the preset).
    use_ema: see ``import_params``.
    allow_pickle: see ``import_params``.

  Returns:
    ``family.describe`` plus ``source`` and ``checkpoint``.
  """
  family = families.get_family(model)
  preset = preset or family.default_preset
  overrides = dict(overrides or {})
  cfg = family.make_config(preset, overrides)
  # Stored in the file's dtype: restoring onto the fp32 training state casts exactly.
  params = import_params(source, family, cfg, use_ema=use_ema, allow_pickle=allow_pickle,
                         keep_file_dtype=True)
  source = os.path.abspath(os.fspath(source))
  out = checkpoints.write_params(out, params, family=family, preset=preset, overrides=overrides,
                                 metadata={"source": source, "use_ema": use_ema})
  return dict(family.describe(cfg, preset), source=source, checkpoint=out)
