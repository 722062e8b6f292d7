"""The mapping between our VAE parameters and the upstream Wan2.1 VAE PyTorch state dict.

Upstream keys are those of ``WanVAE_`` (Wan2.1 ``wan/modules/vae.py``; Cosmos-Predict2's
``tokenizers/tokenizer.py`` ``VAE_`` has the same modules), e.g. ``encoder.conv1.weight``,
``encoder.downsamples.5.time_conv.weight``, ``decoder.upsamples.3.resample.1.weight``,
``encoder.middle.1.to_qkv.weight``, ``conv1.weight``. Layout conversions:

| upstream module | upstream shape | ours |
|---|---|---|
| ``CausalConv3d`` weight | [O, I, kT, kH, kW] | kernel [kT, kH, kW, I, O] |
| ``Conv2d`` 3x3 weight (``resample.1``) | [O, I, 3, 3] | kernel [3, 3, I, O] |
| ``Conv2d`` 1x1 weight (``to_qkv``, ``proj``) | [O, I, 1, 1] | kernel [I, O] |
| ``RMS_norm`` gamma (``images=False`` / ``True``) | [C, 1, 1, 1] / [C, 1, 1] | gamma [C] |
| biases | [O] | bias [O] |

Dropout and ``nn.SiLU`` occupy the other ``Sequential`` indices (``residual.1/4/5``,
``head.1``, ``resample.0``) and own no parameters. ``mappings(cfg)`` lists every tensor in
upstream ``state_dict()`` order.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Iterator, Mapping

import jax
import numpy as np
from flax import nnx

from d4m_jax.export import tensor_files
from d4m_jax.tokenizer import vae
from d4m_jax.tokenizer.config import TokenizerConfig

# kind -> (our shape from the upstream one, upstream -> ours, ours -> upstream)
_KINDS = {
  "conv3d": (lambda s: s[2:] + (s[1], s[0]),
             lambda a: a.transpose(2, 3, 4, 1, 0), lambda a: a.transpose(4, 3, 0, 1, 2)),
  "conv2d": (lambda s: s[2:] + (s[1], s[0]),
             lambda a: a.transpose(2, 3, 1, 0), lambda a: a.transpose(3, 2, 0, 1)),
  "conv1x1": (lambda s: (s[1], s[0]),
              lambda a: a[:, :, 0, 0].T, lambda a: a.T[:, :, None, None]),
  "gamma": (lambda s: s[:1], lambda a: a.reshape(a.shape[0]), None),  # ours -> up: reshape
  "vector": (lambda s: s, lambda a: a, lambda a: a),
}


class StateDictError(ValueError):
  """A state dict that does not match the upstream contract; lists every problem."""


@dataclasses.dataclass(frozen=True)
class ParamMapping:
  """One upstream tensor and its place in our parameter tree.

  Attributes:
    upstream: state-dict key, e.g. ``encoder.downsamples.0.residual.2.weight``.
    upstream_shape: the PyTorch shape.
    path: key path into ``nnx.to_pure_dict(params)``, e.g. ``("encoder", "downsamples", 0,
      "conv1", "kernel")``.
    kind: layout conversion, a key of ``_KINDS``.
  """

  upstream: str
  upstream_shape: tuple[int, ...]
  path: tuple[Any, ...]
  kind: str

  @property
  def shape(self) -> tuple[int, ...]:
    """Our shape."""
    return tuple(_KINDS[self.kind][0](self.upstream_shape))


def _conv3d(up, path, i, o, k=(3, 3, 3)) -> Iterator[ParamMapping]:
  yield ParamMapping(f"{up}.weight", (o, i) + tuple(k), path + ("kernel",), "conv3d")
  yield ParamMapping(f"{up}.bias", (o,), path + ("bias",), "vector")


def _gamma(up, path, c, images=False) -> ParamMapping:
  return ParamMapping(f"{up}.gamma", (c,) + (1,) * (2 if images else 3), path + ("gamma",), "gamma")


def _res(up, path, i, o) -> Iterator[ParamMapping]:
  # residual = Sequential(RMS_norm, SiLU, CausalConv3d, RMS_norm, SiLU, Dropout, CausalConv3d)
  yield _gamma(f"{up}.residual.0", path + ("norm1",), i)
  yield from _conv3d(f"{up}.residual.2", path + ("conv1",), i, o)
  yield _gamma(f"{up}.residual.3", path + ("norm2",), o)
  yield from _conv3d(f"{up}.residual.6", path + ("conv2",), o, o)
  if i != o:
    yield from _conv3d(f"{up}.shortcut", path + ("shortcut",), i, o, (1, 1, 1))


def _attn(up, path, c) -> Iterator[ParamMapping]:
  yield _gamma(f"{up}.norm", path + ("norm",), c, images=True)
  yield ParamMapping(f"{up}.to_qkv.weight", (3 * c, c, 1, 1), path + ("to_qkv_kernel",), "conv1x1")
  yield ParamMapping(f"{up}.to_qkv.bias", (3 * c,), path + ("to_qkv_bias",), "vector")
  yield ParamMapping(f"{up}.proj.weight", (c, c, 1, 1), path + ("proj_kernel",), "conv1x1")
  yield ParamMapping(f"{up}.proj.bias", (c,), path + ("proj_bias",), "vector")


def _resample(up, path, c, mode) -> Iterator[ParamMapping]:
  out = c // 2 if mode.startswith("up") else c
  yield ParamMapping(f"{up}.resample.1.weight", (out, c, 3, 3), path + ("conv", "kernel"), "conv2d")
  yield ParamMapping(f"{up}.resample.1.bias", (out,), path + ("conv", "bias"), "vector")
  if mode == "upsample3d":
    yield from _conv3d(f"{up}.time_conv", path + ("time_conv",), c, 2 * c, (3, 1, 1))
  elif mode == "downsample3d":
    yield from _conv3d(f"{up}.time_conv", path + ("time_conv",), c, c, (3, 1, 1))


def _middle(up, path, c) -> Iterator[ParamMapping]:
  yield from _res(f"{up}.0", path + (0,), c, c)
  yield from _attn(f"{up}.1", path + (1,), c)
  yield from _res(f"{up}.2", path + (2,), c, c)


def mappings(cfg: TokenizerConfig) -> list[ParamMapping]:
  """Every parameter of ``cfg``'s VAE, in upstream ``state_dict()`` order."""
  z, out = cfg.z_dim, []
  enc, dec = cfg.encoder_dims, cfg.decoder_dims
  e = ("encoder",)
  out += _conv3d("encoder.conv1", e + ("conv1",), 3, enc[0])
  n = 0
  for i, (a, b) in enumerate(zip(enc[:-1], enc[1:])):
    for _ in range(cfg.num_res_blocks):
      out += _res(f"encoder.downsamples.{n}", e + ("downsamples", n), a, b)
      a, n = b, n + 1
    if i != len(cfg.dim_mult) - 1:
      mode = "downsample3d" if cfg.temporal_downsample[i] else "downsample2d"
      out += _resample(f"encoder.downsamples.{n}", e + ("downsamples", n), b, mode)
      n += 1
  out += _middle("encoder.middle", e + ("middle",), enc[-1])
  out.append(_gamma("encoder.head.0", e + ("head_norm",), enc[-1]))
  out += _conv3d("encoder.head.2", e + ("head_conv",), enc[-1], 2 * z)
  out += _conv3d("conv1", ("conv1",), 2 * z, 2 * z, (1, 1, 1))
  out += _conv3d("conv2", ("conv2",), z, z, (1, 1, 1))
  d = ("decoder",)
  out += _conv3d("decoder.conv1", d + ("conv1",), z, dec[0])
  out += _middle("decoder.middle", d + ("middle",), dec[0])
  temporal_up, n = cfg.temporal_downsample[::-1], 0
  for i, (a, b) in enumerate(zip(dec[:-1], dec[1:])):
    a = a // 2 if i > 0 else a
    for _ in range(cfg.num_res_blocks + 1):
      out += _res(f"decoder.upsamples.{n}", d + ("upsamples", n), a, b)
      a, n = b, n + 1
    if i != len(cfg.dim_mult) - 1:
      mode = "upsample3d" if temporal_up[i] else "upsample2d"
      out += _resample(f"decoder.upsamples.{n}", d + ("upsamples", n), b, mode)
      n += 1
  out.append(_gamma("decoder.head.0", d + ("head_norm",), dec[-1]))
  out += _conv3d("decoder.head.2", d + ("head_conv",), dec[-1], 3)
  return out


def check_state_dict(state_dict: Mapping[str, Any], cfg: TokenizerConfig, prefix: str = "") -> None:
  """Checks names and shapes against the upstream contract without converting anything.

  Raises:
    StateDictError: listing every missing key (with its expected shape), every unexpected
      key, and every shape mismatch.
  """
  sd = {k[len(prefix):]: v for k, v in state_dict.items() if k.startswith(prefix)}
  foreign = sorted(k for k in state_dict if not k.startswith(prefix))
  want = {m.upstream: m.upstream_shape for m in mappings(cfg)}
  problems = [
    f"  missing: {prefix}{k} (expected shape {s})" for k, s in want.items() if k not in sd
  ]
  problems += [f"  unexpected: {prefix}{k} (shape {tuple(np.shape(sd[k]))})"
               for k in sorted(set(sd) - set(want))]
  problems += [f"  unexpected: {k} (no {prefix!r} prefix)" for k in foreign]
  problems += [
    f"  shape mismatch: {prefix}{k}: got {tuple(np.shape(sd[k]))}, expected {s}"
    for k, s in want.items() if k in sd and tuple(np.shape(sd[k])) != s
  ]
  if problems:
    raise StateDictError(
      f"state dict does not match the Wan2.1 VAE layout for this config "
      f"(base_dim={cfg.base_dim}, z_dim={cfg.z_dim}, dim_mult={cfg.dim_mult}, "
      f"num_res_blocks={cfg.num_res_blocks}): {len(problems)} problem(s)\n" + "\n".join(problems)
    )


def from_torch_state_dict(
  state_dict: Mapping[str, Any], cfg: TokenizerConfig, prefix: str = ""
) -> nnx.State:
  """Our parameters (``nnx.State`` of NumPy arrays, ``cfg.param_dtype``) from an upstream dict.

  Args:
    state_dict: key -> array (NumPy, or anything ``np.asarray`` accepts) in PyTorch layout.
    cfg: the config the weights belong to (``wan2.1`` for the released file).
    prefix: a prefix every key carries (e.g. ``"vae."``), stripped before matching.

  Returns:
    A state with the structure of ``nnx.split(VideoVAE(cfg))[1]``; ``nnx.merge`` it.

  Raises:
    StateDictError: see ``check_state_dict``.
  """
  check_state_dict(state_dict, cfg, prefix)
  _, params = vae.init_abstract(cfg)
  tree = nnx.to_pure_dict(params)
  dtype = np.dtype(cfg.param_dtype)
  for m in mappings(cfg):
    value = _KINDS[m.kind][1](np.asarray(state_dict[prefix + m.upstream]))
    _set(tree, m.path, np.ascontiguousarray(value, dtype=dtype))
  nnx.replace_by_pure_dict(params, tree)
  return params


def to_torch_state_dict(params: Any, cfg: TokenizerConfig, dtype=None) -> dict[str, np.ndarray]:
  """Upstream-layout ``{key: array}`` from our parameters (``nnx.State`` or its pure dict).

  Raises:
    StateDictError: a parameter is missing or has another shape than the config implies.
  """
  tree = nnx.to_pure_dict(params) if isinstance(params, nnx.State) else params
  out, problems = {}, []
  for m in mappings(cfg):
    try:
      value = np.asarray(jax.device_get(_get(tree, m.path)))
    except KeyError:
      problems.append(f"  missing: {'/'.join(map(str, m.path))} (for {m.upstream})")
      continue
    if value.shape != m.shape:
      problems.append(f"  shape mismatch: {'/'.join(map(str, m.path))}: {value.shape} != {m.shape}")
      continue
    up = value.reshape(m.upstream_shape) if m.kind == "gamma" else _KINDS[m.kind][2](value)
    out[m.upstream] = np.ascontiguousarray(up if dtype is None else up.astype(dtype))
  if problems:
    raise StateDictError("params do not match the config:\n" + "\n".join(problems))
  return out


def load_state_dict(
  path: str | os.PathLike, *, allow_pickle: bool = False
) -> dict[str, np.ndarray]:
  """Reads a whole state dict from ``.safetensors``, ``.npz`` or (with torch) ``.pt`` / ``.pth``.

  The released ``Wan2.1_VAE.pth`` is a plain tensor dict, so ``torch.load(weights_only=True)``
  reads it where PyTorch is installed; elsewhere convert it once with
  ``safetensors.torch.save_file(torch.load(p, map_location="cpu"), out)``.

  Raises:
    FileNotFoundError / ValueError / ImportError: see ``tensor_files.StateDictFile``.
  """
  with tensor_files.StateDictFile(path, allow_pickle=allow_pickle) as f:
    return dict(f.items())


def _get(tree, path):
  for key in path:
    tree = tree[key]
  return tree


def _set(tree, path, value):
  for key in path[:-1]:
    tree = tree[key]
  tree[path[-1]] = value
