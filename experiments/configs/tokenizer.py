"""Training the video tokenizer (causal video VAE) and reporting reconstruction quality.

  python -m experiments.train_tokenizer                            # `tiny`, synthetic videos
  python -m experiments.train_tokenizer --config experiments/configs/tokenizer.py:tiny \
      --config.data.path=data/mjx_libero/libero_spatial --workdir runs/tokenizer_tiny
  python -m experiments.train_tokenizer --config experiments/configs/tokenizer.py:wan2.1 \
      --config.model.init_from=Wan2.1_VAE.safetensors --config.data.path=data/mjx_libero

Variants:
  tiny    the `tiny` preset at base width 8 (668,043 parameters) trained for 600 steps on whole
          9-frame 64 x 64 clips, one clip per step, AdamW lr 5e-3 (20 warm-up steps, then linear
          decay to 2.5e-4), L1 + 0.5 edge loss; latents [3, 8, 8, 16]; without data.path it
          trains on synthetic moving shapes. Measured on the distill default's data (8 MJX
          LIBERO-Spatial task-0 demos, 1 held out), on a shared 2-core CPU (2026-12-12): held-out
          whole-frame PSNR 19.1 dB / SSIM 0.72 (2 clips; 18.4 / 0.69 on 8 held-out clips, 15.8 /
          0.59 on the held-out demo's 9-keyframe clip), the scene clearly visible but the arm
          blurred (17.97 dB / 0.66 on 2 clips after the CPU conv change below: float rounding
          differs, so runs differ by about 1 dB). A step costs 0.3-0.45 s of CPU since 3D convs
          run as 2D convs on the CPU (`tokenizer.layers._conv3d_as_2d`; 1.4-1.5 s before). The
          same recipe at batch 8 for 4,000 steps (distill `gpu`, one H100, 196 s) reaches
          26.68 dB / 0.9235 SSIM on 4 held-out clips. The old
          recipe (width 16, 16 x 16 crops, batch 4, lr 2e-3, 200-300 steps) gave 11.3-12.7 dB
          with flat grey frames, below the 18.6 dB of the training set's mean image: crops hide
          where in the (fixed) scene a pixel is, and 200 updates are too few. Eval PSNR was
          15.7 / 17.5 / 19.1 dB after 200 / 400 / 600 steps; resuming for 300 more (schedule
          stretched to 900) gave 19.8 dB / 0.76, so gains are slowing on the CPU budget (set
          optim.cycle_lengths = (trainer.num_steps,) with more steps).
  test    `tiny` at base width 8 on 5-frame 16 x 16 clips for a few steps (CI).
  wan2.1  fine-tunes the released Wan2.1 VAE (`model.init_from`, a .safetensors / .npz / .pth
          state dict with upstream names) on 17-frame 128 x 128 clips in bf16 compute (GPU).
"""

import ml_collections

from d4m_jax import sharding as shd


def _base() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.model = ml_collections.ConfigDict()
  c.model.preset = "tiny"  # d4m_jax.tokenizer.config preset: "tiny" or "wan2.1"
  c.model.overrides = ml_collections.ConfigDict()  # TokenizerConfig field overrides
  c.model.init_from = ""  # upstream state dict (.safetensors / .npz) used when no checkpoint exists
  # Save the trained tokenizer with the measured per-channel latent mean / std (False: keep the
  # preset's, e.g. Wan2.1's published statistics when fine-tuning the released weights).
  c.model.measure_latent_stats = True

  c.loss = ml_collections.ConfigDict()
  c.loss.l1_weight = 1.0  # mean |x_hat - x| on [-1, 1] pixels
  c.loss.l2_weight = 0.0  # mean (x_hat - x)^2
  c.loss.edge_weight = 0.5  # L1 on spatial finite differences (sharpness, no perceptual net)
  c.loss.kl_weight = 1e-6  # KL per latent element

  c.optim = ml_collections.ConfigDict()
  c.optim.lr = 5e-3  # peak, after warm-up; then linear decay to f_min at the last step
  c.optim.b1 = 0.9
  c.optim.b2 = 0.99
  c.optim.eps = 1e-8
  c.optim.weight_decay = 0.0
  c.optim.clip_norm = 1.0
  c.optim.schedule = "lambda_linear"  # linear warm-up from f_start to f_max, decay to f_min
  c.optim.warm_up_steps = (20,)
  c.optim.cycle_lengths = (600,)  # = trainer.num_steps (set together)
  c.optim.f_start = (0.01,)
  c.optim.f_max = (1.0,)
  c.optim.f_min = (0.05,)

  c.data = ml_collections.ConfigDict()
  c.data.path = ""  # episode HDF5 file or directory; "" = synthetic moving shapes
  c.data.image_key = "agentview_rgb"  # camera under obs/
  c.data.frames = 9  # clip length, 1 + 4k
  c.data.frame_stride = 1  # take every n-th stored frame
  c.data.height = 64  # frames are resized to this (synthetic: generated at it)
  c.data.width = 64
  # Whole frames (0), not crops: the scene is the same in every demo, and only whole frames let
  # the zero-padded convs learn where they are and memorise it; crops must push everything
  # through the latent (and attention / border statistics differ from the encoded frames).
  c.data.train_crop = 0  # side of the random square training crops (0: whole frames)
  # One clip per step: with a fixed CPU budget more (noisier) updates beat bigger batches.
  c.data.batch_size = 1  # global batch (a multiple of the data-parallel devices avoids replication)
  c.data.holdout_demos = 1  # demos per file kept out of training for evaluation
  c.data.seed = 0

  c.eval = ml_collections.ConfigDict()
  c.eval.batch_size = 4  # whole-frame clips in the fixed evaluation batch
  c.eval.window = 4  # encode the report clips in upstream's chunks (first frame, then 4 frames)
  c.eval.stats_batches = 4  # training batches used to measure the latent mean / std
  c.eval.save_mp4 = False  # also write clip 0 as GT | reconstruction mp4

  c.mesh = ml_collections.ConfigDict()
  c.mesh.data = 1
  c.mesh.fsdp = -1  # the rest of the devices: batch-parallel (parameters are replicated)
  c.mesh.context = 1
  c.mesh.tensor = 1
  c.mesh.num_devices = 0  # use the first n devices (0 = all)
  # The tokenizer's own rules: batch over the data axes, everything else unsharded (its
  # 127M parameters are small; the causal convs would need halos to split time).
  c.sharding_rules = [
    [shd.BATCH, [shd.DATA_AXIS, shd.FSDP_AXIS]],
    [shd.TIME, None],
    [shd.HEIGHT, None],
    [shd.WIDTH, None],
    [shd.CHANNELS, None],
  ]

  c.trainer = ml_collections.ConfigDict()
  c.trainer.num_steps = 600
  c.trainer.log_every = 50
  c.trainer.save_every = 200
  c.trainer.keep_checkpoints = 2
  c.trainer.async_checkpointing = True
  c.trainer.seed = 0
  c.trainer.eval_every = 200
  return c


def get_config(variant: str = "tiny") -> ml_collections.ConfigDict:
  c = _base()
  if variant == "tiny":
    c.model.overrides.base_dim = 8  # 668,043 parameters; 2.3x cheaper per step than width 16
  elif variant == "test":
    c.model.overrides.base_dim = 8
    c.data.frames, c.data.height, c.data.width, c.data.train_crop = 5, 16, 16, 0
    c.data.batch_size = 4
    c.eval.batch_size = 8
    c.eval.stats_batches = 1
    c.trainer.num_steps = 4
    c.trainer.log_every = 2
    c.trainer.save_every = 0
    c.trainer.eval_every = 2
    c.trainer.async_checkpointing = False
  elif variant == "wan2.1":
    c.model.preset = "wan2.1"
    c.model.measure_latent_stats = False
    c.model.overrides.dtype = "bfloat16"  # upstream encodes in bf16; fp32 master weights
    c.optim.lr = 1e-5
    c.optim.warm_up_steps = (100,)
    c.optim.cycle_lengths, c.optim.f_min = (10_000_000,), (1.0,)  # constant after warm-up
    c.loss.edge_weight = 0.0
    c.data.frames, c.data.height, c.data.width, c.data.train_crop = 17, 128, 128, 0
    c.data.batch_size = 8
    c.eval.stats_batches = 16
    c.trainer.num_steps = 2_000
    c.trainer.log_every = 20
    c.trainer.save_every = 500
    c.trainer.eval_every = 250
  else:
    raise ValueError(f"unknown tokenizer variant {variant!r}: tiny, test, wan2.1")
  c.lock()
  return c
