"""The one mapping between our DiT parameter tree and upstream Cosmos-Predict2 state_dict keys.

Upstream keys (``cosmos_dit.md`` section 2) are ``net.<name>`` with PyTorch ``[out, in]`` Linear
weights; ours are Flax ``[in, out]`` kernels, with block parameters stacked on a leading layer
axis. ``dit_mappings`` lists, in upstream module order, every parameter as a ``ParamMapping``;
``model_info --keys``, the exporter and the importer all use it.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Iterator, Mapping

import numpy as np
from flax import nnx

from d4m_jax.models.dit_config import DiTConfig

PREFIX = "net."


@dataclasses.dataclass(frozen=True)
class ParamMapping:
  """One upstream tensor and where it lives in our params.

  Attributes:
    upstream: the key without ``net.``, e.g. ``blocks.3.self_attn.q_proj.weight``.
    upstream_shape: the PyTorch shape.
    path: key path into our params tree, e.g. ``("blocks", "self_attn", "q_proj", "kernel")``.
    layer: index into the stacked layer axis, or None for unstacked parameters.
    transpose: True for Linear kernels ([in, out] here, [out, in] upstream).
  """

  upstream: str
  upstream_shape: tuple[int, ...]
  path: tuple[str, ...]
  layer: int | None
  transpose: bool


def _linear(up: str, path: tuple[str, ...], fan_in: int, fan_out: int, layer=None):
  return ParamMapping(f"{up}.weight", (fan_out, fan_in), path + ("kernel",), layer, True)


def _norm(up: str, path: tuple[str, ...], n: int, layer=None):
  return ParamMapping(f"{up}.weight", (n,), path + ("scale",), layer, False)


def _attention(prefix: str, path, cfg: DiTConfig, kv_in: int, layer: int) -> Iterator[ParamMapping]:
  d, k = cfg.model_channels, cfg.head_dim
  yield _linear(f"{prefix}.q_proj", path + ("q_proj",), d, d, layer)
  yield _norm(f"{prefix}.q_norm", path + ("q_norm",), k, layer)
  yield _linear(f"{prefix}.k_proj", path + ("k_proj",), kv_in, d, layer)
  yield _norm(f"{prefix}.k_norm", path + ("k_norm",), k, layer)
  yield _linear(f"{prefix}.v_proj", path + ("v_proj",), kv_in, d, layer)
  yield _linear(f"{prefix}.output_proj", path + ("output_proj",), d, d, layer)


def _adaln(prefix: str, path, cfg: DiTConfig, n_chunks: int, layer=None) -> Iterator[ParamMapping]:
  d, r = cfg.model_channels, cfg.adaln_lora_dim
  yield _linear(f"{prefix}.1", path + ("lora_down",), d, r, layer)
  yield _linear(f"{prefix}.2", path + ("lora_up",), r, n_chunks * d, layer)


def dit_mappings(cfg: DiTConfig) -> list[ParamMapping]:
  """Every DiT parameter of ``cfg`` in upstream state_dict order."""
  d = cfg.model_channels
  out = [
    _linear("x_embedder.proj.1", ("x_embedder",), cfg.patch_in_features, d),
    _linear("t_embedder.1.linear_1", ("t_embedder", "linear_1"), d, d),
    _linear("t_embedder.1.linear_2", ("t_embedder", "linear_2"), d, 3 * d),
    _norm("t_embedding_norm", ("t_embedding_norm",), d),
  ]
  for i in range(cfg.num_blocks):
    b = f"blocks.{i}"
    out += _attention(f"{b}.self_attn", ("blocks", "self_attn"), cfg, d, i)
    out += _attention(f"{b}.cross_attn", ("blocks", "cross_attn"), cfg, cfg.crossattn_emb_channels, i)
    out.append(_linear(f"{b}.mlp.layer1", ("blocks", "mlp", "layer1"), d, cfg.mlp_channels, i))
    out.append(_linear(f"{b}.mlp.layer2", ("blocks", "mlp", "layer2"), cfg.mlp_channels, d, i))
    for sub in ("self_attn", "cross_attn", "mlp"):
      out += _adaln(f"{b}.adaln_modulation_{sub}", ("blocks", f"adaln_modulation_{sub}"), cfg, 3, i)
  out.append(_linear("final_layer.linear", ("final_layer", "linear"), d, cfg.patch_out_features))
  out += _adaln("final_layer.adaln_modulation", ("final_layer", "adaln_modulation"), cfg, 2)
  return out


def _get(tree: Any, path: tuple[str, ...]):
  node = tree
  for key in path:
    try:
      node = node[key]
    except (KeyError, TypeError) as e:
      raise KeyError(f"parameter path {'/'.join(path)} not found in params (missing {key!r})") from e
  return node.get_value() if isinstance(node, nnx.Variable) else node


def to_upstream(params: Any, cfg: DiTConfig, dtype=None) -> dict[str, np.ndarray]:
  """Flat ``{"net.<key>": array}`` in PyTorch layout from our params (an ``nnx.State`` or dict).

  Args:
    params: our parameter tree (host or device arrays).
    cfg: the config the params belong to.
    dtype: optional NumPy dtype to cast to (e.g. ``ml_dtypes.bfloat16``).

  Raises:
    ValueError: a parameter's shape disagrees with the upstream contract.
  """
  out = {}
  for m in dit_mappings(cfg):
    value = np.asarray(_get(params, m.path))
    if m.layer is not None:
      value = value[m.layer]
    if m.transpose:
      value = value.T
    if tuple(value.shape) != m.upstream_shape:
      raise ValueError(
        f"{PREFIX}{m.upstream}: shape {tuple(value.shape)} != upstream {m.upstream_shape}"
      )
    out[PREFIX + m.upstream] = np.ascontiguousarray(value if dtype is None else value.astype(dtype))
  return out


def from_upstream(state_dict: Mapping[str, np.ndarray], cfg: DiTConfig) -> dict:
  """Our nested params (plain dict of NumPy arrays, blocks stacked) from an upstream state_dict.

  Keys may carry ``net.`` (or ``net_ema.``) prefixes; buffers (``pos_embedder.*``, ``accum_*``)
  and ``*._extra_state`` are ignored, as the official loader does.

  Raises:
    KeyError: listing every missing parameter.
    ValueError: listing every shape mismatch.
  """
  sd = {}
  for k, v in state_dict.items():
    for p in (PREFIX, "net_ema."):
      if k.startswith(p):
        k = k[len(p):]
        break
    sd[k] = v
  mappings = dit_mappings(cfg)
  missing = [m.upstream for m in mappings if m.upstream not in sd]
  if missing:
    raise KeyError(f"{len(missing)} upstream parameters missing, e.g. {missing[:5]}")
  bad = [
    f"{m.upstream}: {tuple(np.shape(sd[m.upstream]))} != {m.upstream_shape}"
    for m in mappings
    if tuple(np.shape(sd[m.upstream])) != m.upstream_shape
  ]
  if bad:
    raise ValueError("upstream shape mismatch: " + "; ".join(bad[:10]))
  stacked: dict[tuple[str, ...], list] = {}
  tree: dict = {}
  for m in mappings:
    value = np.asarray(sd[m.upstream])
    value = value.T if m.transpose else value
    if m.layer is None:
      _set(tree, m.path, value)
    else:
      stacked.setdefault(m.path, [None] * cfg.num_blocks)[m.layer] = value
  for path, values in stacked.items():
    _set(tree, path, np.stack(values))
  return tree


def _set(tree: dict, path: tuple[str, ...], value):
  for key in path[:-1]:
    tree = tree.setdefault(key, {})
  tree[path[-1]] = value
