"""The PyTorch state-dict names of the action model (ours: there is no upstream release).

Names follow LeRobot's ACT (``modeling_act.py``, ``training_stack.md`` 2.2) where the part exists
there, with torchvision ResNet names inside the backbones, and PyTorch layouts. Every key has
the ``model.`` prefix (LeRobot's ``ACTPolicy.model``); ours -> PyTorch:

  vision (stem, blocks)  ``backbone.conv1``, ``backbone.bn1``,
                         ``backbone.layer{i}.{j}.{conv1,bn1,conv2,bn2,downsample.0,downsample.1}``
                         (Conv2d [O, I, kh, kw] from HWIO kernels; GroupNorm weight / bias [C])
  vision.proj            ``encoder_img_feat_input_proj``: 1x1 Conv2d [D, C, 1, 1], as LeRobot
  imagined_vision        ``imagined_backbone.*``, ``imagined_img_feat_input_proj``
  (vae_)encoder layers   ``{encoder,vae_encoder}.layers.N.self_attn.{in_proj_weight [3D, D],
                         in_proj_bias [3D], out_proj}``, ``linear1``, ``linear2``, ``norm1/2``;
                         ``.norm`` only with pre-norm
  decoder layers         ``decoder.layers.N.{self_attn,multihead_attn,linear1,linear2,norm1..3}``,
                         ``decoder.norm``
  latent / proprio proj  ``encoder_latent_input_proj``, ``encoder_robot_state_input_proj``
  text_proj              ``encoder_text_input_proj`` [D, Dt]
  pos_1d                 ``encoder_1d_feature_pos_embed.weight`` [2 + X, D] (z, proprio, text)
  frame / camera / keyframe embed  ``encoder_{frame,camera,keyframe}_pos_embed.weight``
  query_embed            ``decoder_pos_embed.weight`` [C, D]
  vae_cls, vae_proprio_proj, vae_action_proj, vae_out  ``vae_encoder_cls_embed.weight``,
                         ``vae_encoder_{robot_state,action}_input_proj``,
                         ``vae_encoder_latent_output_proj``
  action_head            ``action_head``; Linear weights are [out, in], LayerNorm weight / bias

"bn" modules are GroupNorm (torchvision's ``norm_layer`` keeps the ``bn`` names), so for the
``act_base`` trunk ``torchvision.models.resnet18(norm_layer=lambda c: nn.GroupNorm(8, c))``
loads ``model.backbone.*``. Attention blocks are ``nn.MultiheadAttention`` (``in_proj_weight`` =
[q; k; v] rows). Fixed tables (sine positions) are recomputed, never stored. ``mappings(cfg)``
lists every tensor in ``d4m_jax.act.torch_module`` ``state_dict()`` order.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Iterator, Mapping

import jax
import numpy as np
from flax import nnx

from d4m_jax.act import model as model_lib
from d4m_jax.act.config import ActConfig
from d4m_jax.tokenizer.upstream_names import StateDictError

PREFIX = "model."

# kind -> (ours -> PyTorch, PyTorch -> ours), per part.
_KINDS = {
  "linear": (lambda a: a.T, lambda a: a.T),  # [in, out] <-> [out, in]
  "conv": (lambda a: a.transpose(3, 2, 0, 1), lambda a: a.transpose(2, 3, 1, 0)),  # HWIO <-> OIHW
  # [C, D] <-> [D, C, 1, 1]
  "conv1x1": (lambda a: a.T[:, :, None, None], lambda a: a[:, :, 0, 0].T),
  "vector": (lambda a: a, lambda a: a),
}


@dataclasses.dataclass(frozen=True)
class ParamMapping:
  """One PyTorch tensor and the leaf (or, for a packed ``in_proj``, the leaves) it holds.

  Attributes:
    upstream: the key, e.g. ``model.encoder.layers.0.self_attn.in_proj_weight``.
    upstream_shape: the PyTorch shape.
    paths: key paths into ``nnx.to_pure_dict(params)``; several parts are stacked on axis 0.
    kind: layout conversion per part, a key of ``_KINDS``.
  """

  upstream: str
  upstream_shape: tuple[int, ...]
  paths: tuple[tuple[Any, ...], ...]
  kind: str

  @property
  def part_shapes(self) -> list[tuple[int, ...]]:
    """Our shape of each part."""
    up = (self.upstream_shape[0] // len(self.paths),) + self.upstream_shape[1:]
    if self.kind == "linear":
      return [up[::-1]] * len(self.paths)
    if self.kind == "conv":
      return [up[2:] + (up[1], up[0])] * len(self.paths)
    if self.kind == "conv1x1":
      return [(up[1], up[0])] * len(self.paths)
    return [up] * len(self.paths)


def _m(up, shape, path, kind) -> ParamMapping:
  return ParamMapping(PREFIX + up, tuple(shape), (tuple(path),), kind)


def _linear(up, path, din, dout) -> Iterator[ParamMapping]:
  yield _m(f"{up}.weight", (dout, din), path + ("kernel",), "linear")
  yield _m(f"{up}.bias", (dout,), path + ("bias",), "vector")


def _norm(up, path, c) -> Iterator[ParamMapping]:
  yield _m(f"{up}.weight", (c,), path + ("scale",), "vector")
  yield _m(f"{up}.bias", (c,), path + ("bias",), "vector")


def _mha(up, path, d) -> Iterator[ParamMapping]:
  # nn.MultiheadAttention registers in_proj_weight, in_proj_bias, then the out_proj Linear.
  qkv = ("q_proj", "k_proj", "v_proj")
  yield ParamMapping(PREFIX + f"{up}.in_proj_weight", (3 * d, d),
                     tuple(path + (n, "kernel") for n in qkv), "linear")
  yield ParamMapping(PREFIX + f"{up}.in_proj_bias", (3 * d,),
                     tuple(path + (n, "bias") for n in qkv), "vector")
  yield from _linear(f"{up}.out_proj", path + ("out_proj",), d, d)


def _ff(up, path, cfg: ActConfig) -> Iterator[ParamMapping]:
  d, f = cfg.dim_model, cfg.dim_feedforward
  yield from _linear(f"{up}.linear1", path + ("ff", "linear1"), d, f)
  yield from _linear(f"{up}.linear2", path + ("ff", "linear2"), f, d)


def _encoder(up, path, cfg: ActConfig, num_layers: int) -> Iterator[ParamMapping]:
  d = cfg.dim_model
  for i in range(num_layers):
    lu, lp = f"{up}.layers.{i}", path + ("layers", i)
    yield from _mha(f"{lu}.self_attn", lp + ("self_attn",), d)
    yield from _ff(lu, lp, cfg)
    for n in ("norm1", "norm2"):
      yield from _norm(f"{lu}.{n}", lp + (n,), d)
  if cfg.pre_norm:
    yield from _norm(f"{up}.norm", path + ("norm",), d)


def _decoder(cfg: ActConfig) -> Iterator[ParamMapping]:
  d = cfg.dim_model
  for i in range(cfg.num_decoder_layers):
    lu, lp = f"decoder.layers.{i}", ("decoder", "layers", i)
    yield from _mha(f"{lu}.self_attn", lp + ("self_attn",), d)
    yield from _mha(f"{lu}.multihead_attn", lp + ("cross_attn",), d)
    yield from _ff(lu, lp, cfg)
    for n in ("norm1", "norm2", "norm3"):
      yield from _norm(f"{lu}.{n}", lp + (n,), d)
  yield from _norm("decoder.norm", ("decoder", "norm"), d)


def _backbone(up, path, cfg: ActConfig) -> Iterator[ParamMapping]:
  ch = cfg.vision_channels
  yield _m(f"{up}.conv1.weight", (ch[0], 3, 7, 7), path + ("stem_conv", "kernel"), "conv")
  yield from _norm(f"{up}.bn1", path + ("stem_norm",), ch[0])
  cin = ch[0]
  for i, cout in enumerate(ch):
    for j in range(cfg.vision_blocks):
      bu, bp = f"{up}.layer{i + 1}.{j}", path + ("blocks", i * cfg.vision_blocks + j)
      yield _m(f"{bu}.conv1.weight", (cout, cin, 3, 3), bp + ("conv1", "kernel"), "conv")
      yield from _norm(f"{bu}.bn1", bp + ("norm1",), cout)
      yield _m(f"{bu}.conv2.weight", (cout, cout, 3, 3), bp + ("conv2", "kernel"), "conv")
      yield from _norm(f"{bu}.bn2", bp + ("norm2",), cout)
      if (i > 0 and j == 0) or cin != cout:  # vision.BasicBlock's shortcut condition
        yield _m(f"{bu}.downsample.0.weight", (cout, cin, 1, 1), bp + ("down_conv", "kernel"),
                 "conv")
        yield from _norm(f"{bu}.downsample.1", bp + ("down_norm",), cout)
      cin = cout


def _img_proj(up, path, cfg: ActConfig) -> Iterator[ParamMapping]:
  c, d = cfg.vision_channels[-1], cfg.dim_model
  yield _m(f"{up}.weight", (d, c, 1, 1), path + ("proj", "kernel"), "conv1x1")
  yield _m(f"{up}.bias", (d,), path + ("proj", "bias"), "vector")


def num_text_tokens(cfg: ActConfig) -> int:
  """X, the encoder's text tokens (1 pooled, or ``max_text_tokens``)."""
  return 1 if cfg.text_tokens == "pooled" else cfg.max_text_tokens


def mappings(cfg: ActConfig) -> list[ParamMapping]:
  """Every parameter of ``cfg``'s model, in ``torch_module.ActionModelTorch`` state_dict order."""
  d, out = cfg.dim_model, []
  if cfg.use_vae:
    out += _encoder("vae_encoder", ("vae_encoder",), cfg, cfg.num_vae_layers)
    out.append(_m("vae_encoder_cls_embed.weight", (1, d), ("vae_cls",), "vector"))
    out += _linear("vae_encoder_robot_state_input_proj", ("vae_proprio_proj",), cfg.proprio_dim, d)
    out += _linear("vae_encoder_action_input_proj", ("vae_action_proj",), cfg.action_dim, d)
    out += _linear("vae_encoder_latent_output_proj", ("vae_out",), d, 2 * cfg.latent_dim)
  out += _backbone("backbone", ("vision",), cfg)
  if cfg.use_imagination:
    out += _backbone("imagined_backbone", ("imagined_vision",), cfg)
  out += _encoder("encoder", ("encoder",), cfg, cfg.num_encoder_layers)
  out += _decoder(cfg)
  out += _linear("encoder_robot_state_input_proj", ("proprio_proj",), cfg.proprio_dim, d)
  out += _linear("encoder_latent_input_proj", ("latent_proj",), cfg.latent_dim, d)
  out += _linear("encoder_text_input_proj", ("text_proj",), cfg.text_dim, d)
  out += _img_proj("encoder_img_feat_input_proj", ("vision",), cfg)
  if cfg.use_imagination:
    out += _img_proj("imagined_img_feat_input_proj", ("imagined_vision",), cfg)
  tables = [("encoder_1d_feature_pos_embed", "pos_1d", 2 + num_text_tokens(cfg)),
            ("encoder_frame_pos_embed", "frame_embed", cfg.num_frames),
            ("encoder_camera_pos_embed", "camera_embed", len(cfg.cameras))]
  if cfg.use_imagination:
    tables.append(("encoder_keyframe_pos_embed", "keyframe_embed", cfg.num_imagined))
  tables.append(("decoder_pos_embed", "query_embed", cfg.chunk_size))
  out += [_m(f"{up}.weight", (n, d), (ours,), "vector") for up, ours, n in tables]
  out += _linear("action_head", ("action_head",), d, cfg.action_dim)
  return out


def _shape(value: Any) -> tuple[int, ...] | None:
  if value is None or isinstance(value, (tuple, list)):
    return None if value is None else tuple(value)
  return tuple(np.shape(value))


def _describe(cfg: ActConfig) -> str:
  return (f"dim_model={cfg.dim_model}, vision_channels={cfg.vision_channels}, "
          f"num_encoder_layers={cfg.num_encoder_layers}, use_vae={cfg.use_vae}, "
          f"use_imagination={cfg.use_imagination}, chunk_size={cfg.chunk_size}")


def check_state_dict(shapes: Mapping[str, Any], cfg: ActConfig, source: str = "state dict"):
  """Checks PyTorch names and shapes without converting anything.

  Args:
    shapes: key -> shape (a tuple, None for a non-tensor entry, or anything with ``.shape``).
    cfg: the config the state dict should hold.
    source: what to call the state dict in the message (its path).

  Raises:
    StateDictError: one error listing every missing key (with its expected shape), every
      unexpected key (with its shape) and every shape mismatch (got, expected).
  """
  got = {k: _shape(v) for k, v in shapes.items()}
  want = {m.upstream: m.upstream_shape for m in mappings(cfg)}
  problems = [f"  missing: {k} (expected shape {s})" for k, s in want.items() if k not in got]
  problems += [f"  unexpected: {k} (shape {got[k]})" for k in sorted(set(got) - set(want))]
  problems += [f"  shape mismatch: {k}: got {got[k]}, expected {s}"
               for k, s in want.items() if k in got and got[k] != s]
  if problems:
    raise StateDictError(
      f"{source} does not match the action model for this config ({_describe(cfg)}): "
      f"{len(problems)} problem(s)\n" + "\n".join(problems))


def _get(tree, path):
  for key in path:
    tree = tree[key]
  return tree.get_value() if isinstance(tree, nnx.Variable) else tree


def to_torch_state_dict(params: Any, cfg: ActConfig, dtype=None) -> dict[str, np.ndarray]:
  """PyTorch-layout ``{key: array}`` from our parameters (``nnx.State`` or its pure dict).

  Args:
    params: the action model's parameters (host or device arrays).
    cfg: the config they belong to.
    dtype: optional NumPy dtype to cast to (e.g. ``ml_dtypes.bfloat16``).

  Raises:
    StateDictError: every missing or mis-shaped parameter, before anything is converted.
  """
  tree = nnx.to_pure_dict(params) if isinstance(params, nnx.State) else params
  maps, problems = mappings(cfg), []
  for m in maps:
    for path, shape in zip(m.paths, m.part_shapes):
      name = "/".join(map(str, path))
      try:
        got = tuple(np.shape(_get(tree, path)))
      except (KeyError, IndexError, TypeError):
        problems.append(f"  missing: {name} (expected shape {shape}, for {m.upstream})")
        continue
      if got != shape:
        problems.append(f"  shape mismatch: {name}: got {got}, expected {shape}")
  if problems:
    raise StateDictError(f"action-model params do not match the config ({_describe(cfg)}): "
                         f"{len(problems)} problem(s)\n" + "\n".join(problems))
  out = {}
  for m in maps:
    parts = [_KINDS[m.kind][0](np.asarray(jax.device_get(_get(tree, p)))) for p in m.paths]
    value = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=0)
    out[m.upstream] = np.ascontiguousarray(value, dtype=dtype or value.dtype)
  return out


def from_torch_state_dict(state_dict: Mapping[str, Any], cfg: ActConfig,
                          source: str = "state dict") -> nnx.State:
  """Our parameters (``nnx.State`` of float32 NumPy arrays) from a PyTorch-layout dict.

  Args:
    state_dict: key -> array (NumPy, or anything ``np.asarray`` accepts) in PyTorch layout.
    cfg: the config the weights belong to.
    source: what to call the state dict in errors.

  Returns:
    A state with the structure of ``model.init_abstract(cfg)[1]``; ``nnx.merge`` it.

  Raises:
    StateDictError: see ``check_state_dict``.
  """
  check_state_dict(state_dict, cfg, source)
  params = model_lib.init_abstract(cfg)[1]
  tree = nnx.to_pure_dict(params)
  for m in mappings(cfg):
    value = np.asarray(state_dict[m.upstream])
    parts = np.split(value, len(m.paths), axis=0) if len(m.paths) > 1 else [value]
    for path, part in zip(m.paths, parts):
      node = tree
      for key in path[:-1]:
        node = node[key]
      node[path[-1]] = np.ascontiguousarray(_KINDS[m.kind][1](part), dtype=np.float32)
  nnx.replace_by_pure_dict(params, tree)
  return params
