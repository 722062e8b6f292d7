"""Trains the video tokenizer and reports reconstruction PSNR / SSIM with GT | recon images.

  python -m experiments.train_tokenizer [--config experiments/configs/tokenizer.py:VARIANT]
      [--config.data.path=<episode dir or file>] [--workdir DIR]

See ``experiments/configs/tokenizer.py`` for the variants. Without ``config.data.path`` the
clips are synthetic moving shapes; with it they are ``obs/<image_key>`` clips of LIBERO-layout
HDF5 episodes (``python -m experiments.collect``), the last ``holdout_demos`` demos of each file
held out for evaluation. Without ``--workdir`` a fresh run directory under ``runs/tokenizer/``
is created; with one, training resumes from its latest checkpoint.

After training, the workdir holds ``ckpt/`` and ``tb/`` (from the trainer), the trained
tokenizer (``tokenizer_config.json`` + ``tokenizer.safetensors``, see
``d4m_jax.tokenizer.saved``; with ``model.measure_latent_stats`` its config carries the measured
per-channel latent mean / std) and the report: ``reconstructions.png`` (per clip: each shown
frame's GT with its reconstruction to the right), ``recon_metrics.json`` (PSNR / SSIM of the
final parameters on the evaluation clips, and of the first evaluation, after one step at the
warm-up's smallest learning rate) and ``latent_stats.json``.

From Python (e.g. a job that needs a tokenizer in its own workdir)::

  from experiments import train_tokenizer
  from experiments.configs import tokenizer as tok_configs
  report = train_tokenizer.run(tok_configs.get_config("tiny"), workdir)  # trains, or reuses
  graphdef, params, cfg = train_tokenizer.load_tokenizer(workdir)
"""

from __future__ import annotations

import functools
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags, logging
from flax import nnx
from ml_collections import config_flags

from d4m_jax import sharding as shd
from d4m_jax import video_files
from d4m_jax.metrics import image_quality
from d4m_jax.tokenizer import config as tok_config
from d4m_jax.tokenizer import losses, saved, upstream_names, vae, video_data
from d4m_jax.tokenizer.saved import load_tokenizer  # noqa: F401  (re-exported for callers)
from d4m_jax.training import checkpoint as ckpt_lib
from d4m_jax.training import metrics_writer
from d4m_jax.training import optimizer as optim_lib
from d4m_jax.training import train_state as ts_lib
from d4m_jax.training import train_step as step_lib
from d4m_jax.training import trainer
from experiments import runtime


def define_flags() -> None:
  """Registers the flags; only when run as a program, since other entry points (and the
  test process, which imports several of them) define flags of the same names."""
  config_flags.DEFINE_config_file(
    "config", os.path.join(os.path.dirname(__file__), "configs", "tokenizer.py"), "Experiment config."
  )
  flags.DEFINE_string("workdir", None, "Run directory (resumes if it has checkpoints).")


_EVAL_STEP = 2**31 - 1  # synthetic eval clips come from a step no training batch uses


def _clean(d) -> dict:
  # ConfigDict overrides -> dataclass kwargs; "" means "leave the default".
  return {k: v for k, v in d.to_dict().items() if v != ""}


def build_datasets(config):
  """(train dataset, fixed eval batch) from ``config.data`` / ``config.eval``."""
  d = config.data
  crop = d.train_crop or None
  if not d.path:
    train = video_data.SyntheticVideos(
      batch_size=d.batch_size, frames=d.frames, height=d.height, width=d.width,
      crop=d.train_crop, seed=d.seed,
    )
    evalset = video_data.SyntheticVideos(
      batch_size=config.eval.batch_size, frames=d.frames, height=d.height, width=d.width,
      seed=d.seed,
    )
    return train, evalset.batch(_EVAL_STEP)
  kw = dict(frames=d.frames, size=(d.height, d.width), frame_stride=d.frame_stride,
            image_key=d.image_key, holdout_demos=d.holdout_demos, seed=d.seed)
  train = video_data.EpisodeVideoClips(d.path, batch_size=d.batch_size, crop=crop,
                                       split="train" if d.holdout_demos else "all", **kw)
  evalset = video_data.EpisodeVideoClips(d.path, batch_size=config.eval.batch_size,
                                         split="eval" if d.holdout_demos else "all", **kw)
  batch = evalset.batch(0)
  evalset.close()
  return train, batch


def build(config):
  """Library objects: (model cfg, loss cfg, optimizer cfg, mesh, rules)."""
  model_cfg = tok_config.get_preset(config.model.preset, **_clean(config.model.overrides))
  loss_cfg = losses.TokenizerLossConfig(**config.loss.to_dict())
  optim_cfg = optim_lib.OptimConfig(**config.optim.to_dict())
  mesh_dict = config.mesh.to_dict()
  n = mesh_dict.pop("num_devices")
  devices = jax.devices()[:n] if n else jax.devices()
  mesh = shd.make_mesh(shd.MeshConfig(**mesh_dict), devices)
  rules = tuple((name, tuple(axes) if isinstance(axes, list) else axes)
                for name, axes in config.sharding_rules)
  return model_cfg, loss_cfg, optim_cfg, mesh, rules


def make_init_fn(model_cfg, optimizer):
  """``rng -> TrainState`` (fp32 params, optimizer state, no EMA), with an RBG init key."""

  def init(rng):
    model_fn = lambda _: vae.VideoVAE(model_cfg, rngs=nnx.Rngs(vae.rbg_key(rng)))
    return ts_lib.make_init_fn(model_fn, optimizer, use_ema=False)(rng)

  return init


def _restore_params(workdir, init_fn, optimizer, mesh, rules, seed):
  abstract = jax.eval_shape(init_fn, jax.random.key(seed))
  shardings = ts_lib.state_shardings(abstract, optimizer, mesh, rules)
  target = jax.tree.map(
    lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shardings
  )
  with ckpt_lib.CheckpointManager(os.path.join(workdir, "ckpt"), async_save=False) as mngr:
    return mngr.restore(None, target).params


def reconstruction_report(graphdef, params, model_cfg, video, window):
  """Encodes (chunked with ``window``) and decodes ``video``; returns metrics and uint8 recon."""
  enc = jax.jit(functools.partial(vae.encode, graphdef), static_argnums=(2,))
  dec = jax.jit(functools.partial(vae.decode, graphdef), static_argnums=(2,))
  z = enc(params, jnp.asarray(video), window)
  recon = np.asarray(jax.device_get(vae.unit_to_uint8(dec(params, z, None))))
  gt = np.asarray(video)
  per_frame_psnr = np.asarray(image_quality.psnr(recon, gt, 255.0))  # [B, T]
  out = {
    "psnr": float(np.mean(per_frame_psnr[np.isfinite(per_frame_psnr)])),
    "psnr_min_frame": float(np.min(per_frame_psnr)),
    "latent_shape": list(z.shape),
  }
  if min(gt.shape[2:4]) >= 11:
    out["ssim"] = float(np.mean(np.asarray(image_quality.ssim(recon, gt, 255.0))))
  return out, recon


def latent_statistics(graphdef, params, batches) -> dict:
  """Per-channel mean / std of the un-normalised posterior mean over ``batches``."""
  moments = jax.jit(lambda p, v: nnx.merge(graphdef, p).moments(v)[0])
  mus = [np.asarray(moments(params, jnp.asarray(b["video"]))) for b in batches]
  flat = np.concatenate([m.reshape(-1, m.shape[-1]) for m in mus])  # [positions, z]
  return {"latent_mean": flat.mean(0).tolist(), "latent_std": flat.std(0).tolist(),
          "num_positions": int(flat.shape[0])}


REPORT_FILE = "recon_metrics.json"


def completed_report(config, workdir: str) -> dict | None:
  """The report of a finished run of exactly ``config`` in ``workdir``, else None."""
  path = os.path.join(workdir, REPORT_FILE)
  if not (os.path.isfile(path) and saved.is_saved(workdir)):
    return None
  with open(path) as f:
    report = json.load(f)
  # Compare through JSON so tuples and lists (ConfigDict vs. file) compare equal.
  same = json.dumps(report.get("config"), sort_keys=True) == json.dumps(
    json.loads(json.dumps(config.to_dict())), sort_keys=True)
  return report if same and report.get("steps") == config.trainer.num_steps else None


def run(config, workdir: str, log_fn=None) -> dict:
  """Trains per ``config`` in ``workdir`` (or reuses a finished run), saves the tokenizer.

  A workdir whose report says it finished this exact config is reused as is; one with
  checkpoints but no report resumes training. Load the result with ``load_tokenizer(workdir)``.

  Args:
    config: an ``experiments/configs/tokenizer.py`` config.
    workdir: run directory (created if needed).
    log_fn: progress-line sink (default absl logging).

  Returns:
    The report (also in ``recon_metrics.json``): ``psnr`` / ``ssim`` (dB / [0, 1], uint8
    reconstructions of the evaluation clips, encoded in ``eval.window`` chunks), ``psnr_step1``
    / ``ssim_step1`` (first evaluation), ``steps``, ``train_metrics``, ``latent_shape``,
    ``tokenizer_dir``, ``grid_png``, ``wall_s`` (training + report) and ``config``.
  """
  log = log_fn or logging.info
  workdir = os.path.abspath(workdir)
  done = completed_report(config, workdir)
  if done is not None:
    log(f"reusing the finished tokenizer run in {workdir} (PSNR {done['psnr']:.2f} dB)")
    return done
  t0 = time.perf_counter()
  model_cfg, loss_cfg, optim_cfg, mesh, rules = build(config)
  train_data, eval_batch = build_datasets(config)
  optimizer = optim_lib.make_optimizer(optim_cfg)
  graphdef, abstract = vae.init_abstract(model_cfg)
  log(f"tokenizer {config.model.preset}: {vae.param_count(abstract):,} parameters; "
      f"clips {tuple(eval_batch['video'].shape[1:])}; mesh {dict(mesh.shape)}")
  init_fn = make_init_fn(model_cfg, optimizer)
  init_params_from = None
  if config.model.init_from:
    path = config.model.init_from
    init_params_from = lambda _: upstream_names.from_torch_state_dict(
      upstream_names.load_state_dict(path), model_cfg)

  def loss_fn(params, batch, rng):
    return losses.tokenizer_loss(params, graphdef, batch, vae.rbg_key(rng), loss_cfg)

  try:
    last = trainer.train(
      workdir=workdir,
      config=trainer.TrainerConfig(**config.trainer.to_dict()),
      mesh=mesh,
      rules=rules,
      init_fn=init_fn,
      optimizer=optimizer,
      step_fn=step_lib.make_train_step(loss_fn, optimizer, None),
      dataset=train_data,
      batch_logical={"video": (shd.BATCH,)},
      config_dict=config.to_dict(),
      init_params_from=init_params_from,
      eval_fn=lambda params, batch: losses.eval_metrics(params, graphdef, batch, loss_cfg),
      eval_batch=eval_batch,
      log_fn=log,
    )
    params = _restore_params(workdir, init_fn, optimizer, mesh, rules, config.trainer.seed)
    with shd.use_mesh(mesh, rules):
      # Whole frames: the statistics must describe the latents that will be encoded (whole
      # 64 x 64 frames give 8 x 8 latents), not those of training crops, which are all border.
      stats = latent_statistics(graphdef, params, [
        train_data.batch(i, crop=False) for i in range(config.eval.stats_batches)])
      if config.model.measure_latent_stats:
        # The trained tokenizer normalises with its own statistics, as Wan2.1 does with its.
        model_cfg = model_cfg.replace(
          latent_mean=stats["latent_mean"], latent_std=[max(s, 1e-6) for s in stats["latent_std"]])
        graphdef, _ = vae.init_abstract(model_cfg)
      report, recon = reconstruction_report(
        graphdef, params, model_cfg, eval_batch["video"], config.eval.window)
  finally:
    if hasattr(train_data, "close"):
      train_data.close()
  scalars = metrics_writer.read_scalars(os.path.join(workdir, "tb"))
  if "eval/psnr" in scalars:  # the trainer evaluates after the first step of a run
    report["psnr_step1"] = scalars["eval/psnr"][0][1]
    report["ssim_step1"] = scalars.get("eval/ssim", [(0, float("nan"))])[0][1]
  report["steps"] = int(last.get("step", 0))
  report["train_metrics"] = {k: v for k, v in last.items() if k != "step"}
  report["grid_png"] = video_files.write_png(
    os.path.join(workdir, "reconstructions.png"),
    video_files.comparison_grid(eval_batch["video"], recon))
  if config.eval.save_mp4:
    report["mp4"] = video_files.write_mp4(
      os.path.join(workdir, "reconstruction.mp4"), eval_batch["video"], recon)
  video_files.write_json(os.path.join(workdir, "latent_stats.json"), stats)
  report["tokenizer_dir"] = saved.save_tokenizer(workdir, params, model_cfg)
  report["wall_s"] = time.perf_counter() - t0
  report["config"] = config.to_dict()
  video_files.write_json(os.path.join(workdir, REPORT_FILE), report)  # last: marks completion
  first = report.get("psnr_step1")
  log(f"reconstruction PSNR {report['psnr']:.2f} dB"
      + (f" (after step 1: {first:.2f} dB)" if first is not None else "")
      + (f", SSIM {report['ssim']:.4f}" if "ssim" in report else "")
      + f" on {eval_batch['video'].shape[0]} clips, {report['wall_s']:.0f} s; report in {workdir}")
  return report


def main(argv):
  del argv
  runtime.setup()
  workdir = runtime.run_workdir(flags.FLAGS.workdir, "tokenizer")
  report = run(flags.FLAGS.config, workdir, log_fn=lambda s: print(s, flush=True))
  print(f"done: psnr {report['psnr']:.3f} ssim {report.get('ssim', float('nan')):.4f}", flush=True)


if __name__ == "__main__":
  define_flags()
  app.run(main)
