"""The model families that export to / import from upstream PyTorch state dicts.

A ``ModelFamily`` bundles what the generic exporter and importer need to know about one model:
how to build its config from a preset, its abstract parameters, the upstream names and shapes,
how to stream our parameters out in upstream layout, and how to read (and check) a file. The
DiT uses ``d4m_jax.export.upstream_names`` (Cosmos-Predict2 ``net.*`` names), the tokenizer
``d4m_jax.tokenizer.upstream_names`` (Wan2.1 VAE names), the action model
``d4m_jax.act.upstream_names`` (our LeRobot-style ACT names, run by ``d4m_jax.act.torch_module``).
Adding a model is one more ``ModelFamily`` in ``FAMILIES`` built on that model's name mapping.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Iterator, Mapping

import jax
import numpy as np
from flax import nnx

from d4m_jax.act import config as act_config
from d4m_jax.act import model as act_model
from d4m_jax.act import upstream_names as act_names
from d4m_jax.export import tensor_files
from d4m_jax.export import upstream_names as dit_names
from d4m_jax.models import dit, dit_config
from d4m_jax.tokenizer import config as tok_config
from d4m_jax.tokenizer import upstream_names as tok_names
from d4m_jax.tokenizer import vae

StateDictError = dit_names.StateDictError


@dataclasses.dataclass(frozen=True)
class ModelFamily:
  """How one model's parameters correspond to an upstream PyTorch state dict.

  Attributes:
    name: the ``--model`` name.
    default_preset: the preset of the released upstream weights.
    make_config: ``(preset, overrides) -> config`` (a frozen dataclass).
    abstract_params: ``config -> nnx.State`` of ``ShapeDtypeStruct`` (nothing allocated).
    upstream_shapes: ``config -> {exported name: shape}`` in upstream ``state_dict()`` order.
    iter_upstream: ``(params, config, dtype) -> iterator of (exported name, array)``, upstream
      layout, one tensor at a time; checks the params first.
    read: ``(StateDictFile, config, use_ema, keep_dtype) -> nnx.State`` of NumPy arrays in the
      config's param dtype (or, with ``keep_dtype`` where the family supports it, the file's
      single float dtype); raises ``StateDictError`` listing every missing / unexpected /
      mis-shaped key before reading any tensor.
  """

  name: str
  default_preset: str
  make_config: Callable[[str, Mapping[str, Any]], Any]
  abstract_params: Callable[[Any], nnx.State]
  upstream_shapes: Callable[[Any], dict[str, tuple[int, ...]]]
  iter_upstream: Callable[[Any, Any, Any], Iterator[tuple[str, np.ndarray]]]
  read: Callable[[tensor_files.StateDictFile, Any, bool | None, bool], nnx.State]

  def describe(self, cfg: Any, preset: str) -> dict[str, Any]:
    """JSON-ready summary of ``cfg`` for the export sidecar."""
    shapes = self.upstream_shapes(cfg)
    return {
      "model": self.name,
      "preset": preset,
      "config": _jsonable(dataclasses.asdict(cfg)),
      "num_tensors": len(shapes),
      "num_parameters": sum(math.prod(s) for s in shapes.values()),
    }


def _jsonable(value):
  if isinstance(value, dict):
    return {k: _jsonable(v) for k, v in value.items()}
  if isinstance(value, (tuple, list)):
    return [_jsonable(v) for v in value]
  return value


def _fill(abstract: nnx.State, tree: dict) -> nnx.State:
  nnx.replace_by_pure_dict(abstract, tree)
  return abstract


def _dit_read(f: tensor_files.StateDictFile, cfg, use_ema: bool | None, keep_dtype: bool):
  shapes = f.shapes()
  prefix = dit_names.select_prefix(shapes, use_ema)
  dit_names.check_state_dict(dit_names.strip_prefix(shapes, prefix), cfg, source=f.path)
  dtype = None
  if keep_dtype:
    # A released bf16 file stays bf16 (lossless, half the memory of fp32); orbax casts to the
    # training dtype when the checkpoint is restored. Mixed files fall back to the config's.
    dtypes = f.dtypes()
    found = {dtypes[prefix + m.upstream] for m in dit_names.dit_mappings(cfg)}
    if len(found) == 1 and jax.dtypes.issubdtype(next(iter(found)), np.floating):  # incl. bf16
      dtype = found.pop()
  tree = dit_names.assemble(lambda k: f.get(prefix + k), cfg, dtype)
  return _fill(dit.init_abstract(cfg)[1], tree)


def _tok_read(f: tensor_files.StateDictFile, cfg, use_ema: bool | None, keep_dtype: bool):
  del keep_dtype  # the VAE is small: always the config's param dtype
  if use_ema:
    raise StateDictError(f"{f.path}: Wan2.1 VAE state dicts have no EMA copy")
  # The check only needs shapes; ShapeDtypeStructs let it run before any tensor is read.
  shapes = {k: jax.ShapeDtypeStruct(s if s is not None else (), np.float32)
            for k, s in f.shapes().items()}
  try:
    tok_names.check_state_dict(shapes, cfg)
  except StateDictError as e:
    raise StateDictError(f"{f.path}: {e}") from None
  return tok_names.from_torch_state_dict(dict(f.items()), cfg)


def _tok_iter(params, cfg, dtype) -> Iterator[tuple[str, np.ndarray]]:
  # The VAE is small (127M parameters for Wan2.1), so converting it in one piece is fine.
  yield from tok_names.to_torch_state_dict(params, cfg, dtype).items()


DIT = ModelFamily(
  name="dit",
  default_preset="cosmos_2b",
  make_config=lambda preset, overrides: dit_config.get_preset(preset, **dict(overrides)),
  abstract_params=lambda cfg: dit.init_abstract(cfg)[1],
  upstream_shapes=lambda cfg: {
    dit_names.PREFIX + m.upstream: m.upstream_shape for m in dit_names.dit_mappings(cfg)
  },
  iter_upstream=dit_names.iter_upstream,
  read=_dit_read,
)

TOKENIZER = ModelFamily(
  name="tokenizer",
  default_preset="wan2.1",
  make_config=lambda preset, overrides: tok_config.get_preset(preset, **dict(overrides)),
  abstract_params=lambda cfg: vae.init_abstract(cfg)[1],
  upstream_shapes=lambda cfg: {m.upstream: m.upstream_shape for m in tok_names.mappings(cfg)},
  iter_upstream=_tok_iter,
  read=_tok_read,
)


def _act_config(preset: str, overrides: Mapping[str, Any]):
  # ConfigDict / JSON overrides carry lists where ActConfig holds tuples (cameras, channels);
  # experiments.train_action leaves unset slots None.
  return act_config.get_config(preset, **{k: tuple(v) if isinstance(v, list) else v
                                          for k, v in overrides.items() if v is not None})


def _act_read(f: tensor_files.StateDictFile, cfg, use_ema: bool | None, keep_dtype: bool):
  del keep_dtype  # small model: always float32, the action model's param dtype
  if use_ema:
    raise StateDictError(f"{f.path}: exported action-model state dicts have no EMA copy")
  act_names.check_state_dict(f.shapes(), cfg, source=f.path)  # shapes only: no tensor read yet
  return act_names.from_torch_state_dict(dict(f.items()), cfg, source=f.path)


ACT = ModelFamily(
  name="act",
  default_preset="act_base",
  make_config=_act_config,
  abstract_params=lambda cfg: act_model.init_abstract(cfg)[1],
  upstream_shapes=lambda cfg: {m.upstream: m.upstream_shape for m in act_names.mappings(cfg)},
  iter_upstream=lambda params, cfg, dtype: iter(act_names.to_torch_state_dict(params, cfg, dtype)
                                                .items()),
  read=_act_read,
)

FAMILIES: Mapping[str, ModelFamily] = {f.name: f for f in (DIT, TOKENIZER, ACT)}


def get_family(name: str) -> ModelFamily:
  """The family called ``name``.

  Raises:
    KeyError: unknown name (lists the known ones).
  """
  if name not in FAMILIES:
    raise KeyError(f"unknown model family {name!r}; known: {sorted(FAMILIES)}")
  return FAMILIES[name]
