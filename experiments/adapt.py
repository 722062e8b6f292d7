"""Domain adaptation / (re)training of the Cosmos DiT with the reconstruction loss.

  python -m experiments.adapt [--config experiments/configs/adapt.py:VARIANT] [--workdir DIR]

See ``experiments/configs/adapt.py`` for the variants. Without ``--workdir`` a fresh run
directory under ``runs/adapt/`` is created; with one, training resumes from its latest checkpoint.
"""

from __future__ import annotations

import os

from absl import app, flags, logging
from ml_collections import config_flags

from d4m_jax import sharding as shd
from d4m_jax.data import latent_shards, synthetic
from d4m_jax.data import loader as loader_lib
from d4m_jax.export import checkpoints as export_ckpt
from d4m_jax.models import dit, dit_config
from d4m_jax.training import ema as ema_lib
from d4m_jax.training import optimizer as optim_lib
from d4m_jax.training import train_state as ts_lib
from d4m_jax.training import train_step as step_lib
from d4m_jax.training import trainer
from d4m_jax.training import world_model_loss as wml
from experiments import runtime

BATCH_LOGICAL = {"latent": (shd.BATCH, shd.TIME), "text": (shd.BATCH,)}


def _clean(d) -> dict:
  # ConfigDict overrides -> dataclass kwargs; "" means "leave the default".
  return {k: v for k, v in d.to_dict().items() if v != ""}


def build(config):
  """Library objects from the config: (model cfg, optimizer, loss cfg, dataset, mesh, rules)."""
  model_cfg = dit_config.get_preset(config.model.preset, **_clean(config.model.overrides))
  optim_cfg = optim_lib.preset(config.optim.preset, **_clean(config.optim.overrides))
  loss_cfg = wml.WorldModelLossConfig(
    noise=config.loss.noise,
    text_dropout=config.loss.text_dropout,
    min_condition_frames=config.loss.min_condition_frames,
    max_condition_frames=config.loss.max_condition_frames,
  )
  d = config.data
  mesh = shd.make_mesh(shd.MeshConfig(**config.mesh.to_dict()))
  rules = tuple((name, tuple(axes) if isinstance(axes, list) else axes)
                for name, axes in config.sharding_rules)
  if d.kind == "synthetic":
    dataset = synthetic.SyntheticLatentVideos(
      batch_size=d.batch_size, frames=d.frames, height=d.height, width=d.width,
      channels=model_cfg.in_channels, text_tokens=d.text_tokens,
      text_dim=model_cfg.crossattn_emb_channels, seed=d.seed,
    )
  elif d.kind == "shards":
    if not d.path:
      raise ValueError("config.data.kind='shards' needs config.data.path")
    shards = latent_shards.LatentShardDataset(d.path, d.batch_size, d.text_tokens, seed=d.seed)
    if shards.text_dim != model_cfg.crossattn_emb_channels:
      raise ValueError(
        f"{d.path}: text width {shards.text_dim} != model crossattn_emb_channels "
        f"{model_cfg.crossattn_emb_channels}"
      )
    if shards.clip_shape[-1] != model_cfg.in_channels:
      raise ValueError(f"{d.path}: latent channels {shards.clip_shape[-1]} != model in_channels "
                       f"{model_cfg.in_channels}")
    # Epoch-shuffled global batches, sharded over the mesh and prefetched in the background.
    dataset = loader_lib.EpochLoader(
      shards, d.batch_size, seed=d.seed, mesh=mesh, rules=rules, batch_logical=BATCH_LOGICAL,
      prefetch=d.prefetch,
    )
  else:
    raise ValueError(f"config.data.kind must be 'synthetic' or 'shards', got {d.kind!r}")
  return model_cfg, optim_cfg, loss_cfg, dataset, mesh, rules


def run(config, workdir: str, log_fn=None) -> dict:
  """Trains per ``config`` in ``workdir``; returns the last logged metrics."""
  model_cfg, optim_cfg, loss_cfg, dataset, mesh, rules = build(config)
  optimizer = optim_lib.make_optimizer(optim_cfg)
  graphdef, abstract = dit.init_abstract(model_cfg)
  (log_fn or logging.info)(
    f"DiT {config.model.preset}: {dit.param_count(abstract):,} parameters; mesh {dict(mesh.shape)}"
  )
  init_fn = ts_lib.make_init_fn(
    lambda rngs: dit.DiT(model_cfg, rngs=rngs), optimizer, use_ema=config.ema.enabled
  )
  loss_fn = lambda params, batch, rng: wml.world_model_loss(params, graphdef, batch, rng, loss_cfg)
  gamma = ema_lib.ema_gamma(config.ema.rate) if config.ema.enabled else None
  step_fn = step_lib.make_train_step(loss_fn, optimizer, gamma)
  init_from = config.model.get("init_from", "")
  init_params_from = (lambda ab: export_ckpt.restore_params(init_from, ab)) if init_from else None
  try:
    return trainer.train(
      workdir=workdir,
      config=trainer.TrainerConfig(**config.trainer.to_dict()),
      mesh=mesh,
      rules=rules,
      init_fn=init_fn,
      init_params_from=init_params_from,
      optimizer=optimizer,
      step_fn=step_fn,
      dataset=dataset,
      batch_logical=BATCH_LOGICAL,
      config_dict=config.to_dict(),
      eval_fn=lambda params, batch: wml.eval_loss(params, graphdef, batch, loss_cfg),
      eval_batch=dataset.batch(2**31 - 1),  # a fixed batch no training step draws (synthetic)
      log_fn=log_fn,
    )
  finally:
    if hasattr(dataset, "close"):  # stops the loader's prefetch thread
      dataset.close()


def define_flags() -> None:
  """Registers --config and --workdir, only when run as a program: other entry points (and the
  test process, which imports several of them) define flags of the same names."""
  config_flags.DEFINE_config_file(
    "config", os.path.join(os.path.dirname(__file__), "configs", "adapt.py"), "Experiment config."
  )
  flags.DEFINE_string("workdir", None, "Run directory (resumes if it has checkpoints).")


def main(argv):
  del argv
  runtime.setup()
  workdir = runtime.run_workdir(flags.FLAGS.workdir, "adapt")
  metrics = run(flags.FLAGS.config, workdir, log_fn=lambda s: print(s, flush=True))
  print(f"done: {metrics}", flush=True)


if __name__ == "__main__":
  define_flags()
  app.run(main)
