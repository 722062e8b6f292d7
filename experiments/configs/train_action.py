"""Training the in-context conditioned action model (``python -m experiments.train_action``).

  python -m experiments.train_action                      # `cpu`: the whole pipeline, 2 CPU cores
  python -m experiments.train_action --config experiments/configs/train_action.py:gpu \
      --config.world_model.dir=runs/distill_gpu --workdir runs/act_gpu
  python -m experiments.train_action --config.imagination.source=oracle   # the demo's keyframes
  python -m experiments.train_action --config.imagination.source=none     # no imagination

Variants:
  cpu   (default) the `cpu` action-model preset (64 px, 9 imagined keyframes, 391,799
        parameters) on scripted LIBERO-Spatial task-0 demos at 64 x 64, imagining with the world
        model of ``python -m experiments.distill`` (``runs/distill_default``) when that exists,
        else the demos' own keyframes; 300 steps, then 10 closed-loop trials of task 0.
  gpu   the `small` preset (128 px real frames; 9 imagined keyframes at 64 px, what the world
        model of ``experiments.distill:gpu`` makes) on 50 demos of each LIBERO-Spatial task at
        128 x 128; 20k steps (not yet run on a GPU), then the full Spatial evaluation.
  test  `tiny`-sized pieces for the tests (a few steps, no evaluation).

imagination.source:
  auto         world_model if ``world_model.dir`` holds a distilled model, else oracle.
  world_model  the distilled student imagines each demo from its first frame and instruction
               (cached once in ``<workdir>/imagination``); the policy imagines at reset.
  oracle       the demo's own keyframes (training only: there is no demo at evaluation time).
  none         no video tokens (the no-imagination ablation).
"""

import dataclasses
import typing

import ml_collections
from ml_collections import config_dict

from d4m_jax.act import config as act_config


def _override_slots() -> ml_collections.ConfigDict:
  """One typed, unset (None) slot per ActConfig field, so the command line can set any of them
  (``--config.model.overrides.chunk_size=20``); unset slots keep the preset's value."""
  slots = ml_collections.ConfigDict()
  hints = typing.get_type_hints(act_config.ActConfig)
  for f in dataclasses.fields(act_config.ActConfig):
    kind = typing.get_origin(hints[f.name]) or hints[f.name]
    if kind is typing.Literal:
      kind = str
    elif kind is typing.Union or str(kind) == "types.UnionType":  # float | None
      kind = next(a for a in typing.get_args(hints[f.name]) if a is not type(None))
    slots[f.name] = config_dict.placeholder(kind)
  return slots


def _base() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.world_model = ml_collections.ConfigDict()
  c.world_model.dir = "runs/distill_default"  # an experiments.distill workdir
  c.world_model.weights = "g_ema"  # the student's EMA ("g_params": raw; "ema": a teacher dir)
  c.world_model.sampler = "student"  # or "teacher" (35-step AB2)
  c.world_model.num_steps = 4

  c.imagination = ml_collections.ConfigDict()
  c.imagination.source = "auto"
  c.imagination.batch_size = 8  # demos imagined per call while building the cache
  c.imagination.seed = 0

  c.collect = ml_collections.ConfigDict()  # when data.path is empty and no world-model demos
  c.collect.suite = "libero_spatial"
  c.collect.tasks = "0"
  c.collect.episodes = 8
  c.collect.batch_size = 8
  c.collect.image_size = 64
  c.collect.seed = 0

  c.data = ml_collections.ConfigDict()
  c.data.path = ""  # episode HDF5 file / directory; "" = the world model's demos, else collect
  c.data.batch_size = 16
  c.data.val_fraction = 0.1  # demos per task held out for the validation loss
  c.data.cache_episodes = 16  # decoded episodes kept in memory
  c.data.prefetch = 2
  c.data.seed = 0

  c.text = ml_collections.ConfigDict()  # the action model's instruction embedding
  c.text.kind = "hash"
  c.text.length = 16
  c.text.dim = 32  # = model text_dim

  c.model = ml_collections.ConfigDict()
  c.model.preset = "cpu"  # d4m_jax.act.config preset
  c.model.overrides = _override_slots()  # ActConfig field overrides (None: the preset's)

  c.optim = ml_collections.ConfigDict()
  c.optim.lr = 3e-4  # ACT's 1e-5 is for 2,000 epochs; a short from-scratch run needs more
  c.optim.weight_decay = 1e-4
  c.optim.clip_norm = 10.0

  c.trainer = ml_collections.ConfigDict()
  c.trainer.num_steps = 300
  c.trainer.log_every = 25
  c.trainer.save_every = 150
  c.trainer.keep_checkpoints = 2
  c.trainer.async_checkpointing = False
  c.trainer.seed = 0
  c.trainer.eval_every = 100

  c.eval = ml_collections.ConfigDict()  # closed loop after training (trials 0: none)
  c.eval.suite = "libero_spatial"
  c.eval.tasks = "0"
  c.eval.trials = 10
  c.eval.reimagine_every = 0
  c.eval.batch_size = 0  # worlds per batch (0: the default)

  c.mesh = ml_collections.ConfigDict()
  c.mesh.data = 1
  c.mesh.fsdp = -1
  c.mesh.context = 1
  c.mesh.tensor = 1
  return c


def get_config(variant: str = "cpu") -> ml_collections.ConfigDict:
  c = _base()
  if variant == "cpu":
    pass
  elif variant == "gpu":
    c.world_model.dir = "runs/distill_gpu"
    c.imagination.source = "world_model"
    c.imagination.batch_size = 32
    c.collect.tasks = "0,1,2,3,4,5,6,7,8,9"
    c.collect.episodes = 50
    c.collect.batch_size = 50
    c.collect.image_size = 128
    c.data.batch_size = 64
    c.data.cache_episodes = 128
    c.model.preset = "small"
    # The distill:gpu world model makes 9 keyframes at 64 x 64 (its tokenizer's frames).
    c.model.overrides.num_imagined = 9
    c.model.overrides.imagined_size = 64
    c.text.dim = 512  # small's text_dim
    c.optim.lr = 1e-4
    c.trainer.num_steps = 20_000
    c.trainer.log_every = 100
    c.trainer.save_every = 2_000
    c.trainer.eval_every = 1_000
    c.trainer.async_checkpointing = True
    c.eval.tasks = ""
    c.eval.trials = 50
  elif variant == "test":
    c.world_model.dir = ""
    c.imagination.source = "oracle"
    c.model.overrides.chunk_size = 4
    c.model.overrides.num_encoder_layers = 1
    c.data.batch_size = 8
    c.trainer.num_steps = 4
    c.trainer.log_every = 2
    c.trainer.save_every = 4
    c.trainer.eval_every = 0
    c.eval.trials = 0
  else:
    raise ValueError(f"unknown train_action variant {variant!r}: cpu, gpu or test")
  return c
