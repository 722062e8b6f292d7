"""Configuration and presets of the Cosmos-Predict2 diffusion transformer.

The presets reproduce the upstream network configs (``cosmos_dit.md`` section 1):

| preset              | variant      | D    | L  | heads | head dim | RoPE extrapolation h/w/t |
|---------------------|--------------|------|----|-------|----------|--------------------------|
| ``cosmos_2b``       | Video2World  | 2048 | 28 | 16    | 128      | 3 / 3 / 1                |
| ``cosmos_14b``      | Video2World  | 5120 | 36 | 40    | 128      | 2 / 2 / 20/24            |
| ``cosmos_0p6b``     | Video2World  | 1280 | 20 | 20    | 64       | 4 / 4 / 1                |
| ``cosmos_*_t2i``    | Text2Image   | same nets, no condition-mask channel, RoPE 4 / 4 / 1    |

Upstream releases the 0.6B net only as Text2Image; ``cosmos_0p6b`` is that net with the
Video2World input channel, a cheap world model for experiments. ``tiny`` is a CPU-test net.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

RematPolicy = Literal[
  "none", "full", "dots", "save_attention", "save_attention_qkv", "save_attention_residual",
  "save_attention_qkv_residual", "save_attention_mlp",
]
AttentionImpl = Literal["auto", "xla", "cudnn"]
ContextParallel = Literal["ulysses", "allgather"]


@dataclasses.dataclass(frozen=True)
class DiTConfig:
  """Hyper-parameters of ``MiniTrainDIT`` / ``MinimalV1LVGDiT``.

  Attributes:
    model_channels: D, the transformer width.
    num_blocks: L, number of transformer blocks.
    num_heads: N; head_dim K = D / N.
    in_channels: latent channels of the video tokenizer (16).
    out_channels: predicted channels (16).
    patch_spatial: spatial patch size (2).
    patch_temporal: temporal patch size (1).
    condition_mask_channel: True for Video2World (adds the condition-mask input channel).
    concat_padding_mask: adds the (all-zero) padding-mask input channel, as upstream.
    adaln_lora_dim: R, rank of the AdaLN-LoRA modulation (256).
    mlp_ratio: F / D (4).
    crossattn_emb_channels: E, width of the text embeddings (T5-11B: 1024).
    max_img_h: maximum latent height (positions in patches are asserted <= max / patch).
    max_img_w: maximum latent width.
    max_frames: maximum latent frames.
    rope_h_extrapolation_ratio: NTK extrapolation ratio of the height RoPE axis.
    rope_w_extrapolation_ratio: same for width.
    rope_t_extrapolation_ratio: same for time.
    norm_eps: epsilon of every LayerNorm / RMSNorm (1e-6).
    param_dtype: storage dtype of the parameters (fp32 master weights).
    dtype: compute dtype (bf16).
    scan_blocks: run the blocks with ``lax.scan`` over stacked parameters.
    remat_policy: activation rematerialisation of each block (see ``dit.remat_policy``).
    attention_impl: "auto" picks cuDNN flash attention on GPU and XLA elsewhere.
    context_parallel: exact self-attention across the ``context`` mesh axis: Ulysses
      all-to-all over heads (upstream's choice) or all-gathered K/V (any head count).
  """

  model_channels: int = 2048
  num_blocks: int = 28
  num_heads: int = 16
  in_channels: int = 16
  out_channels: int = 16
  patch_spatial: int = 2
  patch_temporal: int = 1
  condition_mask_channel: bool = True
  concat_padding_mask: bool = True
  adaln_lora_dim: int = 256
  mlp_ratio: float = 4.0
  crossattn_emb_channels: int = 1024
  max_img_h: int = 240
  max_img_w: int = 240
  max_frames: int = 128
  rope_h_extrapolation_ratio: float = 3.0
  rope_w_extrapolation_ratio: float = 3.0
  rope_t_extrapolation_ratio: float = 1.0
  norm_eps: float = 1e-6
  param_dtype: str = "float32"
  dtype: str = "bfloat16"
  scan_blocks: bool = True
  remat_policy: RematPolicy = "save_attention"
  attention_impl: AttentionImpl = "auto"
  context_parallel: ContextParallel = "ulysses"

  def __post_init__(self):
    if self.model_channels % self.num_heads:
      raise ValueError(
        f"DiTConfig: model_channels {self.model_channels} not divisible by num_heads {self.num_heads}"
      )
    if self.head_dim % 2 or self.head_dim < 6:
      raise ValueError(f"DiTConfig: head_dim {self.head_dim} must be even and >= 6 for 3D RoPE")
    if self.remat_policy not in RematPolicy.__args__:
      raise ValueError(f"DiTConfig: remat_policy {self.remat_policy!r} not in {RematPolicy.__args__}")
    if self.attention_impl not in AttentionImpl.__args__:
      raise ValueError(
        f"DiTConfig: attention_impl {self.attention_impl!r} not in {AttentionImpl.__args__}"
      )
    if self.context_parallel not in ContextParallel.__args__:
      raise ValueError(
        f"DiTConfig: context_parallel {self.context_parallel!r} not in {ContextParallel.__args__}"
      )

  @property
  def head_dim(self) -> int:
    return self.model_channels // self.num_heads

  @property
  def mlp_channels(self) -> int:
    return int(self.model_channels * self.mlp_ratio)

  @property
  def net_in_channels(self) -> int:
    """Input channels after the mask concatenations: 16 + cond mask + pad mask."""
    return self.in_channels + int(self.condition_mask_channel) + int(self.concat_padding_mask)

  @property
  def patch_in_features(self) -> int:
    """Flattened patch features of the patch embedding (72 for Video2World)."""
    return self.net_in_channels * self.patch_spatial**2 * self.patch_temporal

  @property
  def patch_out_features(self) -> int:
    """Flattened output features per token (64)."""
    return self.out_channels * self.patch_spatial**2 * self.patch_temporal

  def replace(self, **changes) -> "DiTConfig":
    return dataclasses.replace(self, **changes)


_NETS = {
  # name: (D, L, heads, rope h/w ratio V2W, rope t ratio V2W)
  "2b": (2048, 28, 16, 3.0, 1.0),
  "14b": (5120, 36, 40, 2.0, 20.0 / 24.0),
  "0p6b": (1280, 20, 20, 4.0, 1.0),
}


def _cosmos(size: str, text2image: bool) -> DiTConfig:
  d, l, h, rope_hw, rope_t = _NETS[size]
  if text2image:  # Every T2I net uses 4 / 4 / 1 (cosmos_dit.md section 1).
    rope_hw, rope_t = 4.0, 1.0
  return DiTConfig(
    model_channels=d,
    num_blocks=l,
    num_heads=h,
    condition_mask_channel=not text2image,
    rope_h_extrapolation_ratio=rope_hw,
    rope_w_extrapolation_ratio=rope_hw,
    rope_t_extrapolation_ratio=rope_t,
  )


def tiny_config(**overrides) -> DiTConfig:
  """A 2-block, 64-wide net for CPU tests (4 heads of 16; text width 32)."""
  base = DiTConfig(
    model_channels=64,
    num_blocks=2,
    num_heads=4,
    adaln_lora_dim=16,
    crossattn_emb_channels=32,
    max_img_h=64,
    max_img_w=64,
    max_frames=32,
    remat_policy="none",
  )
  return base.replace(**overrides)


PRESETS = {
  "tiny": tiny_config,
  "cosmos_0p6b": lambda **kw: _cosmos("0p6b", False).replace(**kw),
  "cosmos_2b": lambda **kw: _cosmos("2b", False).replace(**kw),
  "cosmos_14b": lambda **kw: _cosmos("14b", False).replace(**kw),
  "cosmos_0p6b_t2i": lambda **kw: _cosmos("0p6b", True).replace(**kw),
  "cosmos_2b_t2i": lambda **kw: _cosmos("2b", True).replace(**kw),
  "cosmos_14b_t2i": lambda **kw: _cosmos("14b", True).replace(**kw),
}


def get_preset(name: str, **overrides) -> DiTConfig:
  """Returns the named preset with ``overrides`` applied.

  Raises:
    KeyError: unknown preset name (the message lists the known ones).
  """
  if name not in PRESETS:
    raise KeyError(f"unknown DiT preset {name!r}; known presets: {sorted(PRESETS)}")
  return PRESETS[name](**overrides)
