"""Multi-GPU presets of ``experiments.adapt``: the 2B world model on 8 GPUs, the 14B on 8-64.

  python -m experiments.adapt --config experiments/configs/presets_scale.py:cosmos_14b_32gpu \
      --config.data.path=/data/libero_latents --workdir /ckpt/da14b
  python -m experiments.plan --scale_preset cosmos_14b_32gpu      # predicted memory per GPU

Each preset is the ``adapt`` config of its model (``experiments/configs/adapt.py``: the paper's
recipe, 93 frames at 480p = 24 x 54 x 96 latents, 512 text tokens) with the mesh, global batch
and remat policy set for a device count. Batch = one clip per data-parallel rank (devices / CP),
as upstream. The paper trains with FSDP and context parallelism 2; ``*_cp8`` presets follow
upstream Cosmos's 14B setting (CP 8 on 32 GPUs), which trades per-GPU activation memory for
more all-to-all traffic. Predicted per-GPU memory (``experiments.plan``, fp32 Adam moments,
cuDNN attention) is in ``docs/scale_out.md``.
"""

from __future__ import annotations

import dataclasses

import ml_collections

from experiments.configs import adapt


@dataclasses.dataclass(frozen=True)
class ScalePreset:
  """Mesh and batch of one multi-GPU run.

  Attributes:
    model: ``adapt`` variant (and DiT preset) name.
    devices: GPUs in the run (all processes together).
    context: context-parallel size (latent frames are split over it).
    remat: remat policy of the blocks.
    mu_dtype: AdamW first-moment dtype ("" = fp32, as upstream).
  """

  model: str
  devices: int
  context: int
  remat: str = "save_attention"
  mu_dtype: str = ""

  @property
  def fsdp(self) -> int:
    return self.devices // self.context

  @property
  def batch(self) -> int:
    return self.fsdp  # one clip per data-parallel rank


PRESETS = {
  "cosmos_2b_8gpu": ScalePreset("cosmos_2b", 8, 2),
  "cosmos_14b_8gpu": ScalePreset("cosmos_14b", 8, 2),
  "cosmos_14b_16gpu": ScalePreset("cosmos_14b", 16, 2),
  "cosmos_14b_32gpu": ScalePreset("cosmos_14b", 32, 2),
  "cosmos_14b_64gpu": ScalePreset("cosmos_14b", 64, 2),
  "cosmos_14b_32gpu_cp8": ScalePreset("cosmos_14b", 32, 8),
  "cosmos_14b_64gpu_cp8": ScalePreset("cosmos_14b", 64, 8),
}


def get_preset(name: str) -> ScalePreset:
  """The named preset.

  Raises:
    KeyError: unknown name (the message lists the known ones).
  """
  if name not in PRESETS:
    raise KeyError(f"unknown scale preset {name!r}; known: {sorted(PRESETS)}")
  return PRESETS[name]


def get_config(variant: str = "cosmos_2b_8gpu") -> ml_collections.ConfigDict:
  """The ``adapt`` config of ``variant`` with its mesh, batch and remat policy."""
  p = get_preset(variant)
  c = adapt.get_config(p.model)  # locked: only existing fields may change, as wanted
  c.mesh.data, c.mesh.fsdp, c.mesh.context, c.mesh.tensor = 1, p.fsdp, p.context, 1
  c.data.batch_size = p.batch
  c.model.overrides.remat_policy = p.remat
  c.optim.overrides.mu_dtype = p.mu_dtype
  return c
