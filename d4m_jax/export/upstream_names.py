"""The one mapping between our DiT parameter tree and upstream Cosmos-Predict2 state_dict keys.

Upstream keys (``cosmos_dit.md`` section 2) are ``net.<name>`` with PyTorch ``[out, in]`` Linear
weights; ours are Flax ``[in, out]`` kernels, with block parameters stacked on a leading layer
axis. ``dit_mappings`` lists, in upstream module order, every parameter as a ``ParamMapping``;
``model_info --keys``, the exporter and the importer all use it. ``iter_upstream`` streams our
params out tensor by tensor; ``check_state_dict`` + ``assemble`` bring a file in (``from_upstream``
for an in-memory dict).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Iterable, Iterator, Mapping

import numpy as np
from flax import nnx

from d4m_jax.models.dit_config import DiTConfig
# One error type for every state dict that breaks an upstream contract (DiT and tokenizer).
from d4m_jax.tokenizer.upstream_names import StateDictError

PREFIX = "net."
EMA_PREFIX = "net_ema."  # training checkpoints (and some DCP exports) hold both copies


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


def our_shape(m: ParamMapping, cfg: DiTConfig) -> tuple[int, ...]:
  """The shape of ``m``'s leaf in our params: transposed, with the stacked layer axis."""
  shape = m.upstream_shape[::-1] if m.transpose else m.upstream_shape
  return shape if m.layer is None else (cfg.num_blocks,) + shape


def is_buffer(key: str) -> bool:
  """Whether ``key`` (without prefix) is a non-parameter entry the official loader drops.

  ``pos_embedder.*`` (RoPE tables), the ``accum_*`` training counters and transformer-engine
  ``*._extra_state`` (``cosmos_dit.md`` section 2, non-parameter entries).
  """
  return key.startswith(("pos_embedder.", "accum_")) or key.endswith("_extra_state")


def check_params(params: Any, cfg: DiTConfig) -> None:
  """Checks that ``params`` holds every leaf ``cfg`` needs, with our shapes.

  Raises:
    StateDictError: listing every missing or mis-shaped leaf.
  """
  problems = []
  for m in dit_mappings(cfg):
    if m.layer not in (None, 0):
      continue  # one check per stacked leaf
    try:
      shape = tuple(np.shape(_get(params, m.path)))
    except KeyError:
      problems.append(f"  missing: {'/'.join(m.path)} (expected shape {our_shape(m, cfg)})")
      continue
    if shape != our_shape(m, cfg):
      problems.append(
        f"  shape mismatch: {'/'.join(m.path)}: got {shape}, expected {our_shape(m, cfg)}"
      )
  if problems:
    raise StateDictError(
      f"DiT params do not match the config ({_describe(cfg)}): {len(problems)} problem(s)\n"
      + "\n".join(problems)
    )


def iter_upstream(params: Any, cfg: DiTConfig, dtype=None) -> Iterator[tuple[str, np.ndarray]]:
  """Yields ``("net.<key>", array)`` in PyTorch layout, one tensor at a time, in upstream order.

  Each array is a fresh contiguous copy of one block's slice, so a caller that writes and drops
  it needs one tensor of extra memory, not a second model.

  Args:
    params: our parameter tree (``nnx.State`` or nested dict of host / device arrays).
    cfg: the config the params belong to.
    dtype: optional NumPy dtype to cast to (e.g. ``ml_dtypes.bfloat16``).

  Raises:
    StateDictError: a parameter is missing or mis-shaped (checked before anything is yielded).
  """
  check_params(params, cfg)
  for m in dit_mappings(cfg):
    value = _get(params, m.path)
    if m.layer is not None:
      value = value[m.layer]  # slice first: a device array then transfers one block only
    value = np.asarray(value)
    if m.transpose:
      value = value.T
    yield PREFIX + m.upstream, np.ascontiguousarray(value, dtype=dtype or value.dtype)


def to_upstream(params: Any, cfg: DiTConfig, dtype=None) -> dict[str, np.ndarray]:
  """Flat ``{"net.<key>": array}`` in PyTorch layout from our params (``iter_upstream``)."""
  return dict(iter_upstream(params, cfg, dtype))


def select_prefix(keys: Iterable[str], use_ema: bool | None = None) -> str:
  """The key prefix to read from a file: ``net_ema.``, ``net.`` or ``""`` (bare names).

  Args:
    keys: every key of the file.
    use_ema: True requires ``net_ema.*``; False reads ``net.*``; None (default) takes
      ``net_ema.*`` when present (training checkpoints hold both), else ``net.*``, else bare keys.

  Raises:
    StateDictError: the requested copy is not in the file.
  """
  keys = list(keys)
  has = {p: any(k.startswith(p) for k in keys) for p in (EMA_PREFIX, PREFIX)}
  if use_ema and not has[EMA_PREFIX]:
    raise StateDictError(f"EMA weights requested but no key starts with {EMA_PREFIX!r}")
  if use_ema is False and has[EMA_PREFIX] and not has[PREFIX]:
    raise StateDictError(f"raw weights requested but the file has only {EMA_PREFIX!r} keys")
  if has[EMA_PREFIX] and use_ema is not False:
    return EMA_PREFIX
  return PREFIX if has[PREFIX] else ""


def strip_prefix(shapes: Mapping[str, Any], prefix: str) -> dict[str, Any]:
  """``{key without prefix: value}``; the other copy (``net.`` vs ``net_ema.``) is dropped.

  Keys without ``prefix`` that are not the other copy are kept under their full name, so the
  check reports them as unexpected.
  """
  other = tuple(p for p in (PREFIX, EMA_PREFIX) if p != prefix)
  out = {}
  for k, v in shapes.items():
    if prefix and k.startswith(prefix):
      out[k[len(prefix):]] = v
    elif not k.startswith(other) or not prefix:
      out[k] = v
  return out


def check_state_dict(shapes: Mapping[str, Any], cfg: DiTConfig, source: str = "state dict") -> None:
  """Checks upstream names and shapes (prefix already stripped), ignoring buffers.

  Args:
    shapes: key -> shape (a tuple, or anything with ``.shape``: arrays, ShapeDtypeStructs).
    cfg: the DiT config the file should hold.
    source: what to call the file in the message (its path).

  Raises:
    StateDictError: one error listing every missing key (with its expected shape), every
      unexpected key (with its shape) and every shape mismatch (got, expected).
  """
  got = {k: _shape(v) for k, v in shapes.items() if not is_buffer(k)}
  want = {m.upstream: m.upstream_shape for m in dit_mappings(cfg)}
  problems = [f"  missing: {k} (expected shape {s})" for k, s in want.items() if k not in got]
  problems += [f"  unexpected: {k} (shape {got[k]})" for k in sorted(set(got) - set(want))]
  problems += [
    f"  shape mismatch: {k}: got {got[k]}, expected {s}"
    for k, s in want.items() if k in got and got[k] != s
  ]
  if problems:
    raise StateDictError(
      f"{source} does not match the upstream DiT for this config ({_describe(cfg)}): "
      f"{len(problems)} problem(s)\n" + "\n".join(problems)
    )


def assemble(get: Callable[[str], np.ndarray], cfg: DiTConfig, dtype=None) -> dict:
  """Our nested params (NumPy, blocks stacked) from a per-key reader of checked upstream tensors.

  Stacked leaves are allocated once and filled block by block, so reading a file tensor by
  tensor (``safe_open``) needs one model in our layout plus one upstream tensor.

  Args:
    get: upstream key (without prefix) -> array in PyTorch layout.
    cfg: the config; run ``check_state_dict`` first.
    dtype: storage dtype (default ``cfg.param_dtype``); upstream bf16 is cast exactly.
  """
  dtype = np.dtype(dtype or cfg.param_dtype)
  tree: dict = {}
  stacked: dict[tuple[str, ...], np.ndarray] = {}
  for m in dit_mappings(cfg):
    value = np.asarray(get(m.upstream))
    value = value.T if m.transpose else value
    if m.layer is None:
      _set(tree, m.path, np.ascontiguousarray(value, dtype=dtype))
      continue
    if m.path not in stacked:
      stacked[m.path] = np.empty(our_shape(m, cfg), dtype)
      _set(tree, m.path, stacked[m.path])
    stacked[m.path][m.layer] = value
  return tree


def from_upstream(
  state_dict: Mapping[str, Any], cfg: DiTConfig, use_ema: bool | None = None, dtype=None
) -> dict:
  """Our nested params (plain dict of NumPy arrays, blocks stacked) from an upstream state_dict.

  Keys may carry ``net.`` or ``net_ema.`` prefixes (``select_prefix`` picks the copy); buffers
  (``pos_embedder.*``, ``accum_*``, ``*._extra_state``) are ignored, as the official loader does.

  Raises:
    StateDictError: listing every missing, unexpected and mis-shaped key.
  """
  sd = strip_prefix(state_dict, select_prefix(state_dict, use_ema))
  check_state_dict(sd, cfg)
  return assemble(sd.__getitem__, cfg, dtype)


def _describe(cfg: DiTConfig) -> str:
  return (
    f"model_channels={cfg.model_channels}, num_blocks={cfg.num_blocks}, "
    f"num_heads={cfg.num_heads}, patch_in_features={cfg.patch_in_features}, "
    f"crossattn_emb_channels={cfg.crossattn_emb_channels}"
  )


def _shape(value: Any) -> tuple[int, ...]:
  return tuple(value) if isinstance(value, (tuple, list)) else tuple(np.shape(value))


def _set(tree: dict, path: tuple[str, ...], value):
  for key in path[:-1]:
    tree = tree.setdefault(key, {})
  tree[path[-1]] = value
