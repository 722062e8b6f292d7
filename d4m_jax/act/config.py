"""Configuration and presets of the in-context conditioned action model.

Defaults follow ACT (``training_stack.md`` 2.1 / 2.2: width 512, 8 heads, FF 3200, 4 encoder
layers, one decoder layer (the original uses only its first decoder layer's output), ReLU,
post-norm, dropout 0.1, CVAE with a 32-d latent and a 4-layer encoder, KL weight 10, lr 1e-5,
wd 1e-4) with the paper's additions: a second vision encoder for the imagined keyframes, 8 frames
sampled uniformly from the history plus the current frame, and an instruction token.

The vision encoders are ResNet-18-shaped and trained from scratch with GroupNorm: ImageNet
weights cannot be downloaded at run time here, and frozen BatchNorm statistics mean nothing for a
randomly initialised net.

| preset     | width | heads | FF   | enc | dec | chunk | image | imagined | vision channels    |
|------------|-------|-------|------|-----|-----|-------|-------|----------|--------------------|
| ``tiny``   | 32    | 2     | 64   | 1   | 1   | 8     | 32    | 8 @ 32   | 8, 16              |
| ``cpu``    | 64    | 4     | 256  | 2   | 1   | 10    | 64    | 9 @ 64   | 16, 32, 64         |
| ``small``  | 256   | 8     | 1024 | 4   | 1   | 20    | 128   | 93 @ 128 | 32, 64, 128, 256   |
| ``act_base``| 512  | 8     | 3200 | 4   | 1   | 50    | 128   | 93 @ 128 | 64, 128, 256, 512  |
"""

from __future__ import annotations

import dataclasses
from typing import Literal

# The proprio vector of LIBERO-style data: grip-site position (3), its axis-angle orientation (3),
# the two finger joints (2). Dataset keys (docs/dataset_format.md) in this order.
PROPRIO_KEYS = ("ee_pos", "ee_ori", "gripper_states")
PROPRIO_DIM = 8


@dataclasses.dataclass(frozen=True)
class ActConfig:
  """Hyper-parameters of ``ActionModel``.

  Attributes:
    action_dim: A, 7 for OSC_POSE + gripper.
    proprio_dim: P (``PROPRIO_DIM`` for ``PROPRIO_KEYS``).
    cameras: real cameras, dataset names without ``_rgb`` (agentview, eye_in_hand).
    image_size: side of the real frames fed to the model.
    num_history: past frames sampled uniformly from the episode so far (8 in the paper).
    use_imagination: False gives the no-imagination ablation (no video tokens, no encoder).
    imagined_camera: the camera the world model imagines.
    num_imagined: K keyframes of the imagined video (93 in the paper).
    imagined_size: side of the imagined frames.
    chunk_size: C actions predicted per query.
    dim_model / num_heads / dim_feedforward: transformer width, heads, FF width.
    num_encoder_layers / num_decoder_layers: transformer depth.
    dropout: transformer dropout (training only).
    activation: FF activation.
    pre_norm: pre-LayerNorm blocks (ACT: False, post-norm).
    use_vae: the CVAE of ACT (latent from [CLS, proprio, actions] at training, z = 0 at inference).
    latent_dim / num_vae_layers: CVAE latent width and encoder depth.
    kl_weight: weight of the KL term.
    vision_channels: output channels of the ResNet stages (stride 2 each after a stride-4 stem).
    vision_blocks: BasicBlocks per stage.
    vision_groups: GroupNorm groups.
    history_tokens_side: each real frame's feature map is average-pooled to side x side tokens
      (0: keep the full map).
    imagined_tokens_side: the same for each imagined keyframe (93 keyframes at 4x4 would be 1488
      tokens; 2x2 keeps the sequence near 400).
    text_dim: Dt of the instruction embedding.
    text_tokens: "pooled" (mean of the non-padding rows -> one token) or "all" (every row).
    max_text_tokens: L kept when text_tokens == "all".
    temporal_ensemble_coeff: k of the exp(-k i) ensembling weights (ACT 0.01), None: none.
    dtype: activation dtype ("float32" or "bfloat16"); parameters stay float32.
    attention_impl: "auto" (cuDNN flash attention on GPU for bfloat16, XLA otherwise), "xla" or
      "cudnn"; attention with a key-padding mask (the CVAE encoder, ``text_tokens="all"``) always
      takes the XLA path.
  """

  action_dim: int = 7
  proprio_dim: int = PROPRIO_DIM
  cameras: tuple[str, ...] = ("agentview", "eye_in_hand")
  image_size: int = 128
  num_history: int = 8
  use_imagination: bool = True
  imagined_camera: str = "agentview"
  num_imagined: int = 93
  imagined_size: int = 128
  chunk_size: int = 50
  dim_model: int = 512
  num_heads: int = 8
  dim_feedforward: int = 3200
  num_encoder_layers: int = 4
  num_decoder_layers: int = 1
  dropout: float = 0.1
  activation: Literal["relu", "gelu"] = "relu"
  pre_norm: bool = False
  use_vae: bool = True
  latent_dim: int = 32
  num_vae_layers: int = 4
  kl_weight: float = 10.0
  vision_channels: tuple[int, ...] = (64, 128, 256, 512)
  vision_blocks: int = 2
  vision_groups: int = 8
  history_tokens_side: int = 4
  imagined_tokens_side: int = 2
  text_dim: int = 512
  text_tokens: Literal["pooled", "all"] = "pooled"
  max_text_tokens: int = 32
  temporal_ensemble_coeff: float | None = 0.01
  dtype: str = "float32"
  attention_impl: Literal["auto", "xla", "cudnn"] = "auto"

  def __post_init__(self):
    if self.dim_model % self.num_heads:
      raise ValueError(f"ActConfig: dim_model {self.dim_model} is not divisible by num_heads "
                       f"{self.num_heads}")
    if not self.cameras:
      raise ValueError("ActConfig: cameras must name at least one camera")
    for name, v in (("chunk_size", self.chunk_size), ("image_size", self.image_size),
                    ("num_imagined", self.num_imagined), ("imagined_size", self.imagined_size),
                    ("num_encoder_layers", self.num_encoder_layers),
                    ("num_decoder_layers", self.num_decoder_layers)):
      if v < 1:
        raise ValueError(f"ActConfig: {name} must be >= 1, got {v}")
    if self.num_history < 0:
      raise ValueError(f"ActConfig: num_history must be >= 0, got {self.num_history}")
    stride = 4 * 2 ** (len(self.vision_channels) - 1)
    for name, size, side in (("image_size", self.image_size, self.history_tokens_side),
                             ("imagined_size", self.imagined_size, self.imagined_tokens_side)):
      if size % stride:
        raise ValueError(f"ActConfig: {name} {size} is not a multiple of the vision stride "
                         f"{stride} ({len(self.vision_channels)} stages)")
      if side and (size // stride) % side:
        raise ValueError(f"ActConfig: {name} {size} gives a {size // stride}^2 feature map, "
                         f"which does not pool evenly to {side}^2 tokens")
    if self.dtype not in ("float32", "bfloat16"):
      raise ValueError(f"ActConfig: dtype must be float32 or bfloat16, got {self.dtype!r}")
    if self.attention_impl not in ("auto", "xla", "cudnn"):
      raise ValueError(f"ActConfig: attention_impl must be auto, xla or cudnn, got "
                       f"{self.attention_impl!r}")
    if self.text_tokens not in ("pooled", "all"):
      raise ValueError(f"ActConfig: text_tokens must be pooled or all, got {self.text_tokens!r}")

  @property
  def num_frames(self) -> int:
    """S, the real frames per sample: the sampled history plus the current frame."""
    return self.num_history + 1


PRESETS: dict[str, ActConfig] = {
  "tiny": ActConfig(
    image_size=32, num_imagined=8, imagined_size=32, chunk_size=8, dim_model=32, num_heads=2,
    dim_feedforward=64, num_encoder_layers=1, num_decoder_layers=1, latent_dim=4,
    num_vae_layers=1, vision_channels=(8, 16), vision_blocks=1, vision_groups=4,
    history_tokens_side=2, imagined_tokens_side=1, text_dim=16, dropout=0.0),
  # The CPU pipeline of ``experiments.train_action``: 64 px frames and the 9 keyframes of the
  # ``experiments.distill`` default world model (hash text embeddings of width 32).
  "cpu": ActConfig(
    image_size=64, num_imagined=9, imagined_size=64, chunk_size=10, dim_model=64, num_heads=4,
    dim_feedforward=256, num_encoder_layers=2, num_decoder_layers=1, latent_dim=8,
    num_vae_layers=1, vision_channels=(16, 32, 64), vision_blocks=1, vision_groups=8,
    history_tokens_side=2, imagined_tokens_side=2, text_dim=32),
  "small": ActConfig(
    chunk_size=20, dim_model=256, num_heads=8, dim_feedforward=1024,
    vision_channels=(32, 64, 128, 256), num_vae_layers=2),
  "act_base": ActConfig(),
}


def get_config(preset: str, **overrides) -> ActConfig:
  """A preset with field overrides, e.g. ``get_config("small", text_dim=1024)``.

  Raises:
    KeyError: unknown preset (lists the known ones).
  """
  if preset not in PRESETS:
    raise KeyError(f"unknown action-model preset {preset!r}; known: {sorted(PRESETS)}")
  return dataclasses.replace(PRESETS[preset], **overrides)


def config_to_dict(cfg: ActConfig) -> dict:
  """JSON-ready fields (tuples become lists)."""
  return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()}


def config_from_dict(fields: dict, source: str = "config") -> ActConfig:
  """Inverse of ``config_to_dict``.

  Raises:
    ValueError: unknown fields (names them and ``source``).
  """
  known = {f.name for f in dataclasses.fields(ActConfig)}
  unknown = sorted(set(fields) - known)
  if unknown:
    raise ValueError(f"{source}: unknown ActConfig fields {unknown}")
  return ActConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})
