"""A PyTorch port of ``ActionModel`` that runs exported weights (inference, z = 0).

Needs the optional ``torch`` extra (``pip install 'd4m-jax[torch]'``); nothing else in d4m_jax
imports this module, and it imports neither JAX nor Flax, so it runs where only torch is::

  module = load_exported("act.safetensors")            # reads act.json beside it for the config
  chunk = module({"images": images, "proprio": proprio, "text": text, "imagined": imagined})

Inputs follow the ``d4m_jax.act`` contract as torch tensors (uint8 frames, normalised proprio,
zero text rows as padding); the output is the normalised [B, C, A] float32 chunk that
``d4m_jax.act.model.predict`` returns. The module's ``state_dict()`` keys, order and layouts are
``d4m_jax.act.upstream_names.mappings`` (LeRobot's ACT names), so
``load_state_dict(strict=True)`` accepts an ``experiments.export --model act`` file. The numerics
follow the JAX model: attention scale 1/sqrt(K), torch's LayerNorm / GroupNorm eps 1e-5, GELU
with the tanh approximation (``jax.nn.gelu``'s default), -inf padded 3x3 max-pool, average pooling
of the final map to ``side x side`` cells before the 1x1 projection. It always runs in float32.
"""

from __future__ import annotations

import json
import math
import os
from typing import Mapping

import numpy as np

from d4m_jax.act import config as act_config
from d4m_jax.act.config import ActConfig
from d4m_jax.export import tensor_files

torch = tensor_files.require_torch()
nn = torch.nn
F = torch.nn.functional

_EPS = 1e-5  # LayerNorm and GroupNorm, as the JAX model (torch's defaults)
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


def sine_position_2d(side: int, dim: int, temperature: float = 10000.0) -> torch.Tensor:
  """DETR's normalised 2D sine positions of a ``side x side`` grid (``vision.sine_position_2d``).

  Returns:
    [side^2, dim] float32, row-major, y channels first, (sin, cos) interleaved per frequency.
  """
  half = dim // 2
  pos = torch.arange(1, side + 1, dtype=torch.float32) / (side + 1e-6) * (2 * math.pi)
  j = torch.arange(half)
  freq = temperature ** (2 * torch.div(j, 2, rounding_mode="floor") / half)
  angles = pos[:, None] / freq
  emb = torch.where(j % 2 == 0, torch.sin(angles), torch.cos(angles))  # [side, half]
  ey = emb[:, None, :].expand(side, side, half)
  ex = emb[None, :, :].expand(side, side, half)
  return torch.cat([ey, ex], dim=-1).reshape(side * side, dim)


def sinusoid_table(n: int, d: int) -> torch.Tensor:
  """ACT's fixed 1D table of the CVAE encoder (``model.sinusoid_table``): [n, d] float32."""
  j = torch.arange(d)
  angles = torch.arange(n, dtype=torch.float32)[:, None] / 10000.0 ** (
    2 * torch.div(j, 2, rounding_mode="floor") / d)
  return torch.where(j % 2 == 0, torch.sin(angles), torch.cos(angles))


class BasicBlock(nn.Module):
  """torchvision's BasicBlock with GroupNorm in the ``bn`` slots."""

  def __init__(self, cin: int, cout: int, stride: int, groups: int):
    super().__init__()
    self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
    self.bn1 = nn.GroupNorm(groups, cout, eps=_EPS)
    self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
    self.bn2 = nn.GroupNorm(groups, cout, eps=_EPS)
    self.downsample = None
    if stride != 1 or cin != cout:
      self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False),
                                      nn.GroupNorm(groups, cout, eps=_EPS))

  def forward(self, x):
    h = F.relu(self.bn1(self.conv1(x)))
    h = self.bn2(self.conv2(h))
    return F.relu(h + (x if self.downsample is None else self.downsample(x)))


class Backbone(nn.Module):
  """The ResNet-18-shaped trunk of ``vision.VisionEncoder``: [M, 3, H, W] -> [M, C, h, w]."""

  def __init__(self, cfg: ActConfig):
    super().__init__()
    ch, g = cfg.vision_channels, cfg.vision_groups
    self.conv1 = nn.Conv2d(3, ch[0], 7, 2, 3, bias=False)
    self.bn1 = nn.GroupNorm(g, ch[0], eps=_EPS)
    cin = ch[0]
    for i, cout in enumerate(ch):
      blocks = []
      for j in range(cfg.vision_blocks):
        blocks.append(BasicBlock(cin, cout, 2 if i > 0 and j == 0 else 1, g))
        cin = cout
      self.add_module(f"layer{i + 1}", nn.Sequential(*blocks))
    self.num_stages = len(ch)

  def forward(self, x):
    x = F.max_pool2d(F.relu(self.bn1(self.conv1(x))), 3, 2, 1)
    for i in range(self.num_stages):
      x = getattr(self, f"layer{i + 1}")(x)
    return x


class EncoderLayer(nn.Module):
  """DETR encoder layer (positions on q and k), post- or pre-norm as the config says."""

  def __init__(self, cfg: ActConfig):
    super().__init__()
    d = cfg.dim_model
    self.self_attn = nn.MultiheadAttention(d, cfg.num_heads, batch_first=True)
    self.linear1 = nn.Linear(d, cfg.dim_feedforward)
    self.linear2 = nn.Linear(cfg.dim_feedforward, d)
    self.norm1 = nn.LayerNorm(d, eps=_EPS)
    self.norm2 = nn.LayerNorm(d, eps=_EPS)
    self.pre_norm = cfg.pre_norm
    self.act = _activation(cfg)

  def forward(self, x, pos, pad):
    """x [B, S, D]; pos [S, D]; pad [B, S] bool (True: ignore) or None."""
    h = self.norm1(x) if self.pre_norm else x
    x = x + self.self_attn(h + pos, h + pos, h, key_padding_mask=pad, need_weights=False)[0]
    x = x if self.pre_norm else self.norm1(x)
    h = self.norm2(x) if self.pre_norm else x
    x = x + self.linear2(self.act(self.linear1(h)))
    return x if self.pre_norm else self.norm2(x)


class DecoderLayer(nn.Module):
  """DETR decoder layer: query self-attention, cross-attention to the memory, feed-forward."""

  def __init__(self, cfg: ActConfig):
    super().__init__()
    d = cfg.dim_model
    self.self_attn = nn.MultiheadAttention(d, cfg.num_heads, batch_first=True)
    self.multihead_attn = nn.MultiheadAttention(d, cfg.num_heads, batch_first=True)
    self.linear1 = nn.Linear(d, cfg.dim_feedforward)
    self.linear2 = nn.Linear(cfg.dim_feedforward, d)
    self.norm1 = nn.LayerNorm(d, eps=_EPS)
    self.norm2 = nn.LayerNorm(d, eps=_EPS)
    self.norm3 = nn.LayerNorm(d, eps=_EPS)
    self.pre_norm = cfg.pre_norm
    self.act = _activation(cfg)

  def forward(self, x, query_pos, memory, memory_pos, pad):
    pre = self.pre_norm
    h = self.norm1(x) if pre else x
    q = h + query_pos
    x = x + self.self_attn(q, q, h, need_weights=False)[0]
    x = x if pre else self.norm1(x)
    h = self.norm2(x) if pre else x
    x = x + self.multihead_attn(h + query_pos, memory + memory_pos, memory, key_padding_mask=pad,
                                need_weights=False)[0]
    x = x if pre else self.norm2(x)
    h = self.norm3(x) if pre else x
    x = x + self.linear2(self.act(self.linear1(h)))
    return x if pre else self.norm3(x)


class Encoder(nn.Module):
  """A stack of ``EncoderLayer``; a final LayerNorm only with pre-norm."""

  def __init__(self, cfg: ActConfig, num_layers: int):
    super().__init__()
    self.layers = nn.ModuleList([EncoderLayer(cfg) for _ in range(num_layers)])
    self.norm = nn.LayerNorm(cfg.dim_model, eps=_EPS) if cfg.pre_norm else None

  def forward(self, x, pos, pad):
    for layer in self.layers:
      x = layer(x, pos, pad)
    return x if self.norm is None else self.norm(x)


class Decoder(nn.Module):
  """A stack of ``DecoderLayer`` and a final LayerNorm."""

  def __init__(self, cfg: ActConfig):
    super().__init__()
    self.layers = nn.ModuleList([DecoderLayer(cfg) for _ in range(cfg.num_decoder_layers)])
    self.norm = nn.LayerNorm(cfg.dim_model, eps=_EPS)

  def forward(self, x, query_pos, memory, memory_pos, pad):
    for layer in self.layers:
      x = layer(x, query_pos, memory, memory_pos, pad)
    return self.norm(x)


def _activation(cfg: ActConfig):
  return F.relu if cfg.activation == "relu" else (lambda x: F.gelu(x, approximate="tanh"))


class ActCore(nn.Module):
  """The network under the ``model.`` prefix (LeRobot's ``ACT``); registration order is
  ``upstream_names.mappings`` order."""

  def __init__(self, cfg: ActConfig):
    super().__init__()
    d = cfg.dim_model
    if cfg.use_vae:
      self.vae_encoder = Encoder(cfg, cfg.num_vae_layers)
      self.vae_encoder_cls_embed = nn.Embedding(1, d)
      self.vae_encoder_robot_state_input_proj = nn.Linear(cfg.proprio_dim, d)
      self.vae_encoder_action_input_proj = nn.Linear(cfg.action_dim, d)
      self.vae_encoder_latent_output_proj = nn.Linear(d, 2 * cfg.latent_dim)
    self.backbone = Backbone(cfg)
    if cfg.use_imagination:
      self.imagined_backbone = Backbone(cfg)
    self.encoder = Encoder(cfg, cfg.num_encoder_layers)
    self.decoder = Decoder(cfg)
    self.encoder_robot_state_input_proj = nn.Linear(cfg.proprio_dim, d)
    self.encoder_latent_input_proj = nn.Linear(cfg.latent_dim, d)
    self.encoder_text_input_proj = nn.Linear(cfg.text_dim, d)
    self.encoder_img_feat_input_proj = nn.Conv2d(cfg.vision_channels[-1], d, 1)
    if cfg.use_imagination:
      self.imagined_img_feat_input_proj = nn.Conv2d(cfg.vision_channels[-1], d, 1)
    num_text = 1 if cfg.text_tokens == "pooled" else cfg.max_text_tokens
    self.encoder_1d_feature_pos_embed = nn.Embedding(2 + num_text, d)
    self.encoder_frame_pos_embed = nn.Embedding(cfg.num_frames, d)
    self.encoder_camera_pos_embed = nn.Embedding(len(cfg.cameras), d)
    if cfg.use_imagination:
      self.encoder_keyframe_pos_embed = nn.Embedding(cfg.num_imagined, d)
    self.decoder_pos_embed = nn.Embedding(cfg.chunk_size, d)
    self.action_head = nn.Linear(d, cfg.action_dim)


def _check(batch, key: str, shape: tuple, what: str, dtype=None):
  if key not in batch:
    raise ValueError(f"ActionModelTorch: batch has no {key!r} ({what}); keys: {sorted(batch)}")
  x = batch[key]
  if x.ndim != len(shape) or any(e is not None and e != s for e, s in zip(shape, x.shape)):
    want = "(" + ", ".join("?" if e is None else str(e) for e in shape) + ")"
    raise ValueError(f"ActionModelTorch: batch[{key!r}] has shape {tuple(x.shape)}, expected "
                     f"{what} {want}")
  if dtype is not None and x.dtype != dtype:
    raise ValueError(f"ActionModelTorch: batch[{key!r}] has dtype {x.dtype}, expected {dtype}")


class ActionModelTorch(nn.Module):
  """The action model for inference in PyTorch: ``module(batch) -> [B, C, A]`` at z = 0.

  Args (constructor):
    cfg: the ``ActConfig`` the weights were exported with.
  """

  def __init__(self, cfg: ActConfig):
    super().__init__()
    self.cfg = cfg
    self.model = ActCore(cfg)
    side = lambda size, s: s or size // (4 * 2 ** (len(cfg.vision_channels) - 1))
    self.sides = (side(cfg.image_size, cfg.history_tokens_side),
                  side(cfg.imagined_size, cfg.imagined_tokens_side))
    # Fixed tables are buffers outside the state dict, as they are not parameters of the JAX model.
    self.register_buffer("image_mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), False)
    self.register_buffer("image_std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), False)
    self.register_buffer("real_pos", sine_position_2d(self.sides[0], cfg.dim_model), False)
    self.register_buffer("imagined_pos", sine_position_2d(self.sides[1], cfg.dim_model), False)
    self.eval()

  def _tokens(self, frames, backbone, proj, side):
    """[..., H, W, 3] uint8 -> [..., side^2, D] (``vision.VisionEncoder``)."""
    lead = frames.shape[:-3]
    x = frames.reshape((-1,) + tuple(frames.shape[-3:])).permute(0, 3, 1, 2).float() / 255.0
    x = backbone((x - self.image_mean) / self.image_std)
    x = proj(F.avg_pool2d(x, x.shape[-1] // side))  # [M, D, side, side]
    return x.flatten(2).transpose(1, 2).reshape(lead + (side * side, self.cfg.dim_model))

  def _text(self, text):
    """[B, L, Dt] -> tokens [B, X, D] and their padding mask [B, X] (True: ignore) or None."""
    cfg, text = self.cfg, text.float()
    valid = text.square().sum(-1) > 0
    if cfg.text_tokens == "pooled":
      count = valid.sum(1, keepdim=True).clamp(min=1)
      pooled = torch.where(valid[..., None], text, 0.0).sum(1) / count
      return self.model.encoder_text_input_proj(pooled)[:, None], None
    x = cfg.max_text_tokens
    if text.shape[1] < x:
      text = F.pad(text, (0, 0, 0, x - text.shape[1]))
      valid = F.pad(valid, (0, x - valid.shape[1]))
    return self.model.encoder_text_input_proj(text[:, :x]), ~valid[:, :x]

  @torch.no_grad()
  def forward(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """Predicts the normalised chunk with the CVAE latent at its prior mean (z = 0).

    Args:
      batch: ``images`` [B, S, N, H, W, 3] uint8, ``proprio`` [B, P], ``text`` [B, L, Dt],
        ``imagined`` [B, K, Hi, Wi, 3] uint8 (with ``use_imagination``); other keys ignored.

    Returns:
      [B, C, A] float32.

    Raises:
      ValueError: a missing or misshapen entry (names the key and the expected shape).
    """
    cfg, m = self.cfg, self.model
    _check(batch, "proprio", (None, cfg.proprio_dim), "[B, P]")
    b, d = batch["proprio"].shape[0], cfg.dim_model
    hw = cfg.image_size
    _check(batch, "images", (b, cfg.num_frames, len(cfg.cameras), hw, hw, 3),
           "[B, S, N, H, W, 3]", torch.uint8)
    _check(batch, "text", (b, None, cfg.text_dim), "[B, L, Dt]")
    z = torch.zeros(b, cfg.latent_dim, device=self.real_pos.device)
    text, text_pad = self._text(batch["text"])
    tokens = [m.encoder_latent_input_proj(z)[:, None],
              m.encoder_robot_state_input_proj(batch["proprio"].float())[:, None], text]
    real = self._tokens(batch["images"], m.backbone, m.encoder_img_feat_input_proj, self.sides[0])
    real_pos = (self.real_pos[None, None] + m.encoder_frame_pos_embed.weight[:, None, None]
                + m.encoder_camera_pos_embed.weight[None, :, None])
    tokens.append(real.reshape(b, -1, d))
    pos = [m.encoder_1d_feature_pos_embed.weight, real_pos.reshape(-1, d)]
    if cfg.use_imagination:
      hi = cfg.imagined_size
      _check(batch, "imagined", (b, cfg.num_imagined, hi, hi, 3), "[B, K, Hi, Wi, 3]",
             torch.uint8)
      imagined = self._tokens(batch["imagined"], m.imagined_backbone,
                              m.imagined_img_feat_input_proj, self.sides[1])
      tokens.append(imagined.reshape(b, -1, d))
      pos.append((self.imagined_pos[None] + m.encoder_keyframe_pos_embed.weight[:, None])
                 .reshape(-1, d))
    x, pos = torch.cat(tokens, 1), torch.cat(pos, 0)
    pad = None
    if text_pad is not None:
      rest = x.shape[1] - 2 - text_pad.shape[1]
      pad = torch.cat([text_pad.new_zeros(b, 2), text_pad, text_pad.new_zeros(b, rest)], 1)
    memory = m.encoder(x, pos, pad)
    queries = torch.zeros(b, cfg.chunk_size, d, device=x.device)  # DETR's zero targets
    h = m.decoder(queries, m.decoder_pos_embed.weight, memory, pos, pad)
    return m.action_head(h)

  @torch.no_grad()
  def posterior(self, proprio: torch.Tensor, actions: torch.Tensor, is_pad: torch.Tensor):
    """The CVAE posterior (``ActionModel._posterior``) of a demonstrated chunk.

    Args:
      proprio: [B, P] normalised; actions: [B, C, A] normalised; is_pad: [B, C] bool.

    Returns:
      (mu, logvar), each [B, latent_dim] float32.

    Raises:
      ValueError: the config has no CVAE.
    """
    cfg, m = self.cfg, self.model
    if not cfg.use_vae:
      raise ValueError("ActionModelTorch.posterior: this config has use_vae=False")
    b = proprio.shape[0]
    x = torch.cat([m.vae_encoder_cls_embed.weight[None].expand(b, 1, cfg.dim_model),
                   m.vae_encoder_robot_state_input_proj(proprio.float())[:, None],
                   m.vae_encoder_action_input_proj(actions.float())], 1)
    pad = torch.cat([is_pad.new_zeros(b, 2), is_pad], 1)
    out = m.vae_encoder(x, sinusoid_table(x.shape[1], cfg.dim_model).to(x.device), pad)
    return m.vae_encoder_latent_output_proj(out[:, 0]).chunk(2, dim=-1)


def load_exported(path: str | os.PathLike, config: ActConfig | None = None) -> ActionModelTorch:
  """An ``ActionModelTorch`` with the weights of an exported file, in eval mode.

  Args:
    path: ``.safetensors`` / ``.pt`` written by ``experiments.export --model act``.
    config: the model config; default: read from the JSON sidecar beside ``path``.

  Raises:
    FileNotFoundError: no file, or no sidecar and no ``config``.
    ValueError: a sidecar of another model family, or keys / shapes that do not match (the
      message lists every missing, unexpected and mis-shaped key).
  """
  path = os.fspath(path)
  if config is None:
    sidecar = os.path.splitext(path)[0] + ".json"
    if not os.path.isfile(sidecar):
      raise FileNotFoundError(f"{path}: no sidecar {sidecar} to read the ActConfig from; pass "
                              f"config=")
    with open(sidecar) as f:
      info = json.load(f)
    if info.get("model") != "act":
      raise ValueError(f"{sidecar}: model is {info.get('model')!r}, expected 'act'")
    config = act_config.config_from_dict(info["config"], source=sidecar)
  module = ActionModelTorch(config)
  with tensor_files.StateDictFile(path) as f:
    state = {k: torch.from_numpy(np.asarray(v, np.float32)) for k, v in f.items()}
  want = module.state_dict()
  problems = [f"  missing: {k} (expected shape {tuple(v.shape)})"
              for k, v in want.items() if k not in state]
  problems += [f"  unexpected: {k} (shape {tuple(state[k].shape)})"
               for k in sorted(set(state) - set(want))]
  problems += [f"  shape mismatch: {k}: got {tuple(state[k].shape)}, expected {tuple(v.shape)}"
               for k, v in want.items() if k in state and state[k].shape != v.shape]
  if problems:
    raise ValueError(f"{path} does not fit ActionModelTorch for its config: {len(problems)} "
                     f"problem(s)\n" + "\n".join(problems))
  module.load_state_dict(state, strict=True)
  return module
