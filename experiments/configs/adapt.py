"""Domain adaptation / (re)training of the Cosmos DiT with the reconstruction loss.

  python -m experiments.adapt                                      # `cpu` variant, synthetic data
  python -m experiments.adapt --config experiments/configs/adapt.py:tiny --workdir /tmp/run
  python -m experiments.adapt --config experiments/configs/adapt.py:cosmos_2b \
      --config.data.kind=shards --config.data.path=/data/libero_latents --workdir /ckpt/da2b

``data.kind=shards`` reads a directory of latent shards, e.g. the tokenized 93-keyframe videos
and instruction embeddings of collected demos written by ``python -m experiments.pretokenize``,
in epoch-shuffled, mesh-sharded, prefetched batches (``d4m_jax.data.loader``). Training is
image-to-video, as in the paper: every sample is conditioned on its first latent frame only
(``loss.min/max_condition_frames`` = 1; upstream Video2World draws 1 or 2).

Variants:
  cpu        a 4-block, 128-wide DiT on synthetic moving-blob latents; ~5 min on 2 CPU cores.
  tiny       the test net, a few steps (CI smoke runs).
  cosmos_2b  the paper's recipe: 2B Video2World, 93 frames at 480p (24 x 54 x 96 latents), lr
             2^-14.5, one 1,000-step lambda-linear cycle (f_max 0.6 -> 0), power EMA, FSDP over
             every device with context parallelism 2 (as upstream), save every 500.
  cosmos_14b the 14B recipe (weight decay 0.2, f_max 0.25, context parallelism 8).
"""

import ml_collections

from d4m_jax import sharding as shd


def _base() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.model = ml_collections.ConfigDict()
  c.model.preset = "tiny"  # a d4m_jax.models.dit_config preset
  c.model.overrides = ml_collections.ConfigDict()  # DiTConfig field overrides
  # Start a fresh run from these weights (an `experiments.import_weights` output directory);
  # ignored when the workdir already has checkpoints (then it resumes).
  c.model.init_from = ""

  c.optim = ml_collections.ConfigDict()
  c.optim.preset = "v2w_2b"  # d4m_jax.training.optimizer.PRESETS: the paper's recipe
  c.optim.overrides = ml_collections.ConfigDict()

  c.loss = ml_collections.ConfigDict()
  c.loss.noise = "log_normal"  # paper's domain adaptation: log sigma ~ N(0, 1); or "cosmos"
  c.loss.text_dropout = 0.2  # classifier-free guidance dropout
  c.loss.min_condition_frames = 1
  c.loss.max_condition_frames = 1  # image-to-video from the first frame (the paper)

  c.ema = ml_collections.ConfigDict()
  c.ema.enabled = True
  c.ema.rate = 0.1  # power-EMA sigma_rel (gamma ~ 6.94)

  c.data = ml_collections.ConfigDict()
  c.data.kind = "synthetic"  # "synthetic" or "shards" (d4m_jax.data.latent_shards)
  c.data.path = ""  # shard directory for kind="shards"
  c.data.batch_size = 2  # global batch
  c.data.frames = 4  # latent frames T (synthetic)
  c.data.height = 16  # latent H (synthetic)
  c.data.width = 16  # latent W (synthetic)
  c.data.text_tokens = 16  # X (T5: 512)
  c.data.seed = 0
  c.data.prefetch = 2  # batches prepared ahead in a background thread (kind="shards")

  c.mesh = ml_collections.ConfigDict()
  c.mesh.data = 1
  c.mesh.fsdp = -1  # the rest of the devices
  c.mesh.context = 1
  c.mesh.tensor = 1
  # Logical -> mesh axis rules (d4m_jax.sharding): [logical name, mesh axis | [axes] | None].
  c.sharding_rules = [[name, list(axes) if isinstance(axes, tuple) else axes]
                      for name, axes in shd.DEFAULT_RULES]

  c.trainer = ml_collections.ConfigDict()
  c.trainer.num_steps = 20
  c.trainer.log_every = 5
  c.trainer.save_every = 10
  c.trainer.keep_checkpoints = 3
  c.trainer.async_checkpointing = True
  c.trainer.seed = 0
  c.trainer.eval_every = 10  # deterministic eval loss (fixed noise and sigmas)
  return c


def get_config(variant: str = "cpu") -> ml_collections.ConfigDict:
  c = _base()
  if variant == "tiny":
    pass
  elif variant == "cpu":
    c.model.overrides.model_channels = 128
    c.model.overrides.num_blocks = 4
    c.model.overrides.num_heads = 4
    c.model.overrides.adaln_lora_dim = 32
    c.data.batch_size = 4
    # A constant lr (no 1,000-step decay) so a short run shows learning.
    c.optim.overrides.lr = 3e-4
    c.optim.overrides.schedule = "constant"
    c.trainer.num_steps = 300
    c.trainer.log_every = 25
    c.trainer.save_every = 100
    c.trainer.eval_every = 50
  elif variant in ("cosmos_2b", "cosmos_14b"):
    c.model.preset = variant
    c.model.overrides.remat_policy = "save_attention"
    c.optim.preset = "v2w_2b" if variant == "cosmos_2b" else "v2w_14b"
    c.optim.overrides.mu_dtype = ""  # fp32 moments, as upstream
    c.loss.noise = "log_normal"
    c.data.kind = "shards"
    c.data.batch_size = 4  # 1 clip per data-parallel rank: 8 GPUs / CP 2 (2B), 32 / CP 8 (14B)
    c.data.frames, c.data.height, c.data.width = 24, 54, 96
    c.data.text_tokens = 512
    c.mesh.context = 2 if variant == "cosmos_2b" else 8
    c.trainer.num_steps = 10_000  # the paper's LIBERO run
    c.trainer.log_every = 10
    c.trainer.save_every = 500
    c.trainer.eval_every = 100
  else:
    raise ValueError(f"unknown adapt variant {variant!r}: cpu, tiny, cosmos_2b, cosmos_14b")
  c.lock()
  return c
