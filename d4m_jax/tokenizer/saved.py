"""A trained tokenizer on disk: its config as JSON and its weights under the upstream names.

A saved tokenizer is a directory with two files, both written atomically:

* ``tokenizer_config.json``: ``{"format": FORMAT, "config": {TokenizerConfig fields}}``, the
  latent statistics included, so ``encode`` / ``decode`` normalise exactly as at save time;
* ``tokenizer.safetensors``: float32 weights named and laid out like the upstream Wan2.1 VAE
  state dict (``upstream_names``), so the same file loads into PyTorch ``WanVAE_`` for a
  config with the released architecture.

``experiments.train_tokenizer`` writes one into its workdir when training ends; other jobs
(distillation, latent-shard encoding) read it with ``load_tokenizer``::

  graphdef, params, cfg = load_tokenizer(workdir)
  z = vae.encode(graphdef, params, video_uint8, "config")   # [B, 1 + k, H / 8, W / 8, 16]
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from d4m_jax import video_files
from d4m_jax.export import tensor_files
from d4m_jax.tokenizer import upstream_names, vae
from d4m_jax.tokenizer.config import TokenizerConfig

FORMAT = "d4m_jax.tokenizer/1"
CONFIG_FILE = "tokenizer_config.json"
WEIGHTS_FILE = "tokenizer.safetensors"


def config_to_dict(cfg: TokenizerConfig) -> dict[str, Any]:
  """The config's fields as JSON-ready values (tuples become lists)."""
  return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()}


def config_from_dict(fields: dict[str, Any], source: str = "config") -> TokenizerConfig:
  """The inverse of ``config_to_dict``.

  Raises:
    ValueError: unknown or missing field names (all listed, naming ``source``).
  """
  known = {f.name for f in dataclasses.fields(TokenizerConfig)}
  unknown, missing = sorted(set(fields) - known), sorted(known - set(fields))
  if unknown or missing:
    raise ValueError(
      f"{source}: tokenizer config fields do not match TokenizerConfig: unknown {unknown}, "
      f"missing {missing}"
    )
  return TokenizerConfig(**fields)


def is_saved(directory: str | os.PathLike) -> bool:
  """Whether ``directory`` holds both files of a saved tokenizer."""
  d = os.fspath(directory)
  return all(os.path.isfile(os.path.join(d, f)) for f in (CONFIG_FILE, WEIGHTS_FILE))


def save_tokenizer(directory: str | os.PathLike, params: Any, cfg: TokenizerConfig) -> str:
  """Writes ``params`` (``nnx.State`` or its pure dict) and ``cfg`` into ``directory``.

  The weights file is replaced before the config, so a reader that finds the new config also
  finds the matching weights.

  Returns:
    The directory (absolute).

  Raises:
    upstream_names.StateDictError: ``params`` does not have the structure ``cfg`` implies.
  """
  directory = os.path.abspath(os.fspath(directory))
  state = upstream_names.to_torch_state_dict(params, cfg, dtype=np.float32)
  tensor_files.write_safetensors(
    os.path.join(directory, WEIGHTS_FILE),
    {k: (v.shape, v.dtype) for k, v in state.items()},
    state.items(),
    metadata={"format": FORMAT},
  )
  video_files.write_json(
    os.path.join(directory, CONFIG_FILE), {"format": FORMAT, "config": config_to_dict(cfg)}
  )
  return directory


def read_config(directory: str | os.PathLike) -> TokenizerConfig:
  """The ``TokenizerConfig`` saved in ``directory``.

  Raises:
    FileNotFoundError: no config file (names the path).
    ValueError: not a saved-tokenizer config (wrong format tag or fields).
  """
  path = os.path.join(os.fspath(directory), CONFIG_FILE)
  if not os.path.isfile(path):
    raise FileNotFoundError(
      f"{path}: no saved tokenizer config (train one with python -m experiments.train_tokenizer)"
    )
  with open(path) as f:
    payload = json.load(f)
  if not isinstance(payload, dict) or payload.get("format") != FORMAT or "config" not in payload:
    raise ValueError(f"{path}: expected {{'format': {FORMAT!r}, 'config': {{...}}}}")
  return config_from_dict(payload["config"], path)


def load_tokenizer(directory: str | os.PathLike, dtype: str | None = None):
  """Reads a tokenizer saved by ``save_tokenizer`` (e.g. a ``train_tokenizer`` workdir).

  Args:
    directory: the directory holding ``tokenizer_config.json`` and ``tokenizer.safetensors``.
    dtype: optional compute dtype override (e.g. ``"bfloat16"``); parameters stay float32.

  Returns:
    ``(graphdef, params, cfg)``: the ``VideoVAE`` graph, its parameters as an ``nnx.State`` of
    jax arrays, and the config (with the saved latent statistics). Use them with
    ``vae.encode(graphdef, params, video)`` / ``vae.decode(graphdef, params, z)``.

  Raises:
    FileNotFoundError: a file is missing.
    ValueError: a malformed config; ``upstream_names.StateDictError`` (a ``ValueError``)
      listing every missing, unexpected or mis-shaped weight.
  """
  directory = os.fspath(directory)
  cfg = read_config(directory)
  if dtype is not None:
    cfg = cfg.replace(dtype=dtype)
  weights = os.path.join(directory, WEIGHTS_FILE)
  if not os.path.isfile(weights):
    raise FileNotFoundError(f"{weights}: the config is there but the weights file is missing")
  params = upstream_names.from_torch_state_dict(upstream_names.load_state_dict(weights), cfg)
  graphdef, _ = vae.init_abstract(cfg)
  return graphdef, jax.tree.map(jnp.asarray, params), cfg
