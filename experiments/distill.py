"""Latent adversarial distillation end to end: the project's main command.

  python -m experiments.distill [--config experiments/configs/distill.py:VARIANT]
      [--workdir DIR] [--json FILE]

With no arguments it runs the ``cpu`` variant in ``runs/distill_default``: each stage reuses
its output in the workdir if present, else makes it:

  collect/     scripted-expert MJX demos (``experiments.collect``)
  tokenizer/   a tiny video tokenizer trained on them (``experiments.train_tokenizer``)
  latents/     9-keyframe latent clips + hash text embeddings (``experiments.pretokenize``)
  teacher/     the DiT adapted on those latents (``experiments.adapt``)
  distill/     the distilled student (``d4m_jax.distill``): ckpt/, tb/
  results/     table.json, and GT | teacher | student videos (mp4 + gif)

and prints the table: teacher at 35/10/5/1 AB2 steps and student at 8/4/2/1 few-step steps,
with FVD, SSIM, PSNR, LPIPS against the tokenizer-decoded ground truth and seconds per video
(sampling only, compiled, on this machine).
"""

from __future__ import annotations

import json
import os
import time

from absl import app, flags, logging
from ml_collections import config_flags

from mjx_envs import evaluation as _mjx_evaluation

_mjx_evaluation.configure_cpu_xla_flags()  # before JAX initialises its backend (MJX on CPU)

import jax  # noqa: E402
import ml_collections  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

from d4m_jax import diffusion  # noqa: E402
from d4m_jax import sharding as shd  # noqa: E402
from d4m_jax import video_files  # noqa: E402
from d4m_jax.distill import discriminator as disc  # noqa: E402
from d4m_jax.distill import distill_loop  # noqa: E402
from d4m_jax.distill import distill_state as dst  # noqa: E402
from d4m_jax.distill import distill_step as dstep  # noqa: E402
from d4m_jax.distill import evaluation as distill_eval  # noqa: E402
from d4m_jax.models import dit, dit_config  # noqa: E402
from d4m_jax.training import checkpoint as ckpt_lib  # noqa: E402
from d4m_jax.training import ema as ema_lib  # noqa: E402
from d4m_jax.training import optimizer as optim_lib  # noqa: E402
from d4m_jax.training import train_state as ts_lib  # noqa: E402
from d4m_jax.training import trainer  # noqa: E402
from d4m_jax.training import world_model_loss as wml  # noqa: E402
from experiments import adapt, pretokenize, runtime, train_tokenizer  # noqa: E402




def define_flags() -> None:
  """Registers --config, --workdir and --json, only when run as a program (as experiments.adapt
  does): the test process imports several entry points."""
  config_flags.DEFINE_config_file(
    "config", os.path.join(os.path.dirname(__file__), "configs", "distill.py"),
    "Experiment config.")
  flags.DEFINE_string("workdir", os.path.join("runs", "distill_default"),
                      "Run directory; finished stages in it are reused.")
  flags.DEFINE_string("json", "", "Also write the results table (JSON) to this file.")


BATCH_LOGICAL = {"latent": (shd.BATCH, shd.TIME), "text": (shd.BATCH,)}


def _unlocked(config) -> ml_collections.ConfigDict:
  return ml_collections.ConfigDict(config.to_dict())


# --- Stages that make the teacher's data (other helpers' entry points) ------------------------


def stage_collect(config, workdir: str, log) -> str:
  """Scripted-expert demos in ``workdir/collect`` (skipped when they exist)."""
  out = os.path.join(workdir, "collect")
  summary = os.path.join(out, config.collect.suite, "collect_summary.json")
  if os.path.exists(summary):
    log(f"[collect] reusing {out}")
    return os.path.join(out, config.collect.suite)
  from experiments import collect  # pylint: disable=import-outside-toplevel

  c = config.collect
  args = collect.parse_args([
    "--suite", c.suite, "--tasks", c.tasks, "--episodes", str(c.episodes), "--out", out,
    "--batch_size", str(c.batch_size), "--image_size", str(c.image_size), "--seed", str(c.seed)])
  collect.run(args)
  return os.path.join(out, c.suite)


def stage_tokenizer(config, workdir: str, data_dir: str, log) -> str:
  """A tokenizer trained on the demos in ``workdir/tokenizer`` (skipped when reported)."""
  out = os.path.join(workdir, "tokenizer")
  if os.path.exists(os.path.join(out, "recon_metrics.json")):
    log(f"[tokenizer] reusing {out}")
    return out
  tc = _unlocked(config.tokenizer)
  tc.data.path = data_dir
  train_tokenizer.run(tc, out, log_fn=log)
  return out


def load_tokenizer(config, tok_dir: str):
  """``(graphdef, params, cfg)`` of the trained tokenizer (``pretokenize.load_tokenizer``)."""
  return pretokenize.load_tokenizer(config.tokenizer.model.preset, tok_dir)


def stage_pretokenize(config, workdir: str, data_dir: str, tokenizer, log) -> str:
  """Keyframe latent shards with text embeddings in ``workdir/latents`` (skipped if present)."""
  out = os.path.join(workdir, "latents")
  if os.path.exists(os.path.join(out, "summary.json")):
    log(f"[pretokenize] reusing {out}")
    return out
  from d4m_jax import text as text_lib  # pylint: disable=import-outside-toplevel
  from d4m_jax.data import episodes as episodes_lib  # pylint: disable=import-outside-toplevel

  p = config.pretokenize
  encoder = text_lib.make_text_encoder("hash", length=p.text_length, dim=p.text_dim)
  with episodes_lib.open_episodes(data_dir) as episodes:
    pretokenize.run(episodes, tokenizer, encoder, out, p.num_keyframes)
  return out


def teacher_config(config, shards_dir: str | None) -> ml_collections.ConfigDict:
  tc = _unlocked(config.teacher)
  if shards_dir:
    tc.data.kind, tc.data.path = "shards", shards_dir
  return tc


def stage_teacher(config, workdir: str, shards_dir: str | None, log) -> str:
  """The adapted teacher in ``workdir/teacher`` (skipped when its last step is saved)."""
  out = os.path.join(workdir, "teacher")
  tc = teacher_config(config, shards_dir)
  ckpt_dir = os.path.join(out, "ckpt")
  if os.path.isdir(ckpt_dir):
    with ckpt_lib.CheckpointManager(ckpt_dir, async_save=False) as m:
      if (m.latest_step() or 0) >= tc.trainer.num_steps:
        log(f"[teacher] reusing {out} (step {m.latest_step()})")
        return out
  adapt.run(tc, out, log_fn=log)
  return out


def load_teacher(tc, teacher_dir: str, model_cfg, optim_cfg, mesh, rules):
  """``(graphdef, params, shardings)``: the teacher's EMA (or raw) parameters on the mesh."""
  optimizer = optim_lib.make_optimizer(optim_cfg)
  init_fn = ts_lib.make_init_fn(lambda r: dit.DiT(model_cfg, rngs=r), optimizer,
                                use_ema=tc.ema.enabled)
  abstract = jax.eval_shape(init_fn, jax.random.key(tc.trainer.seed))
  shardings = ts_lib.state_shardings(abstract, optimizer, mesh, rules)
  target = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
                        abstract, shardings)
  with ckpt_lib.CheckpointManager(os.path.join(teacher_dir, "ckpt"), async_save=False) as m:
    state = m.restore(None, target)
  graphdef, _ = dit.init_abstract(model_cfg)
  params = state.ema if state.ema is not None else state.params
  return graphdef, params, shardings.params


# --- Distillation ------------------------------------------------------------------------------


def build_distill(config, model_cfg, graphdef):
  """(DistillConfig, heads_fn, heads graphdef, indices, G optimizer, D optimizer, EMA gamma)."""
  l = config.loss
  dcfg = disc.DiscriminatorConfig(
    feature_indices=tuple(config.disc.feature_indices), hidden_channels=config.disc.hidden_channels,
    kernel_size=tuple(config.disc.kernel_size), num_groups=config.disc.num_groups)
  indices = dcfg.resolve_indices(model_cfg.num_blocks)
  heads_fn = lambda rngs: disc.make_heads(model_cfg, dcfg, rngs)
  heads_graphdef, _ = nnx.split(nnx.eval_shape(lambda: heads_fn(nnx.Rngs(0))))
  tl = config.teacher.loss
  distill_cfg = dstep.DistillConfig(
    schedule=diffusion.FewStepSchedule(l.num_levels, l.sigma_min, l.sigma_max, l.p),
    adv_weight=l.adv_weight, rec_weight=l.rec_weight, rec_loss_scale=l.rec_loss_scale,
    da_weight=l.da_weight,
    da_loss=wml.WorldModelLossConfig(
      noise="log_normal", loss_scale=l.da_loss_scale, text_dropout=l.text_dropout,
      min_condition_frames=tl.min_condition_frames, max_condition_frames=tl.max_condition_frames),
    min_condition_frames=tl.min_condition_frames, max_condition_frames=tl.max_condition_frames,
  )
  g_opt = optim_lib.make_optimizer(optim_lib.preset(config.g_optim.preset,
                                                    **adapt._clean(config.g_optim.overrides)))
  d_opt = optim_lib.make_optimizer(optim_lib.preset(config.d_optim.preset,
                                                    **adapt._clean(config.d_optim.overrides)))
  gamma = ema_lib.ema_gamma(config.ema.rate) if config.ema.enabled else None
  return distill_cfg, heads_fn, heads_graphdef, indices, g_opt, d_opt, gamma


def stage_distill(config, workdir, graphdef, model_cfg, teacher, teacher_sh, dataset, mesh,
                  rules, log):
  """Distils (or resumes) into ``workdir/distill``; returns (final state, last metrics)."""
  distill_cfg, heads_fn, heads_graphdef, indices, g_opt, d_opt, gamma = build_distill(
    config, model_cfg, graphdef)
  log(f"[distill] heads on teacher blocks {indices}; T_g = {distill_cfg.schedule.num_levels}, "
      f"lambda = {distill_cfg.adv_weight}")
  step_fn = dstep.make_distill_step(graphdef, heads_graphdef, indices, distill_cfg, g_opt, d_opt,
                                    gamma)
  state, last = distill_loop.distill(
    workdir=os.path.join(workdir, "distill"),
    config=trainer.TrainerConfig(**config.trainer.to_dict()), mesh=mesh, rules=rules,
    teacher_params=teacher, teacher_shardings=teacher_sh,
    init_fn=dst.make_init_fn(heads_fn, g_opt, d_opt, config.ema.enabled),
    g_optimizer=g_opt, d_optimizer=d_opt, step_fn=step_fn, dataset=dataset,
    batch_logical=BATCH_LOGICAL, config_dict=config.to_dict(), log_fn=log)
  return state, last


# --- Evaluation --------------------------------------------------------------------------------


def eval_config(config, steps: dict | None = None) -> distill_eval.EvalConfig:
  """The library ``EvalConfig`` from ``config.eval`` / ``config.loss`` (``steps`` overrides)."""
  e, l = config.eval, config.loss
  kw = dict(
    teacher_steps=tuple(e.teacher_steps), student_steps=tuple(e.student_steps),
    schedule=diffusion.FewStepSchedule(l.num_levels, l.sigma_min, l.sigma_max, l.p),
    condition_frames=e.condition_frames, guidance=e.guidance, stochastic=e.stochastic,
    fvd=e.fvd, lpips=e.lpips, fvd_shrinkage=e.fvd_shrinkage, seed=e.seed)
  kw.update(steps or {})
  return distill_eval.EvalConfig(**kw)


format_table = distill_eval.format_table


def save_videos(results_dir: str, videos: dict, config) -> dict:
  """GT | teacher | student side by side for every clip (mp4 + gif) at the largest step counts."""
  e = config.eval
  tk, sk = e.teacher_steps[0], e.student_steps[0]
  side = np.concatenate([videos["gt"], videos[f"teacher_{tk}"], videos[f"student_{sk}"]], axis=3)
  paths = {}
  for i in range(side.shape[0]):
    base = os.path.join(results_dir, f"gt_teacher{tk}_student{sk}_clip{i}")
    try:
      paths[f"mp4_{i}"] = video_files.write_video_mp4(base + ".mp4", side[i], fps=e.fps)
    except OSError as err:  # no mp4 encoder in this OpenCV build: the gif still carries it
      logging.warning("mp4 not written: %s", err)
    paths[f"gif_{i}"] = video_files.write_gif(base + ".gif", side[i], fps=e.fps)
  return paths


# --- The whole pipeline ------------------------------------------------------------------------


class StageClock:
  """Wall and process-CPU seconds per stage (``lap(name)`` closes the stage running since the
  previous lap)."""

  def __init__(self, log=None):
    self.log = log
    self.wall: dict[str, float] = {}
    self.cpu: dict[str, float] = {}
    self._t, self._c = time.perf_counter(), time.process_time()

  def lap(self, name: str) -> None:
    t, c = time.perf_counter(), time.process_time()
    self.wall[name], self.cpu[name] = t - self._t, c - self._c
    self._t, self._c = t, c
    if self.log is not None:
      self.log(f"[time] {name}: {self.wall[name]:.1f} s wall, {self.cpu[name]:.1f} s cpu")


def prepare_teacher(config, workdir: str, log) -> dict:
  """Runs (or reuses) every stage up to the adapted teacher and loads it.

  Returns:
    ``{"tokenizer", "dataset", "mesh", "rules", "graphdef", "model_cfg", "teacher",
    "teacher_sh", "clock"}`` (tokenizer None without the mjx pipeline).
  """
  clock, tokenizer, shards = StageClock(log), None, None
  if config.pipeline == "mjx":
    data_dir = stage_collect(config, workdir, log)
    clock.lap("collect")
    tok_dir = stage_tokenizer(config, workdir, data_dir, log)
    clock.lap("tokenizer")
    tokenizer = load_tokenizer(config, tok_dir)
    shards = stage_pretokenize(config, workdir, data_dir, tokenizer, log)
    clock.lap("pretokenize")
  elif config.pipeline == "shards":
    shards = config.teacher.data.path
  elif config.pipeline != "synthetic":
    raise ValueError(f"config.pipeline must be mjx, shards or synthetic, got {config.pipeline!r}")
  stage_teacher(config, workdir, shards, log)
  clock.lap("teacher")
  teacher_dir = os.path.join(workdir, "teacher")
  tc = teacher_config(config, shards)
  model_cfg, optim_cfg, _, dataset, mesh, rules = adapt.build(tc)
  graphdef, teacher, teacher_sh = load_teacher(tc, teacher_dir, model_cfg, optim_cfg, mesh, rules)
  return {"tokenizer": tokenizer, "dataset": dataset, "mesh": mesh, "rules": rules,
          "graphdef": graphdef, "model_cfg": model_cfg, "teacher": teacher,
          "teacher_sh": teacher_sh, "clock": clock}


def eval_batch(config, dataset) -> dict:
  """The fixed evaluation clips: the first ``num_videos`` distinct clips of a shard dataset, or
  (synthetic data) a batch of a step no distillation step uses."""
  n = config.eval.num_videos
  dataset = getattr(dataset, "source", dataset)  # an EpochLoader's LatentShardDataset
  if hasattr(dataset, "example"):
    if len(dataset) < n:
      raise ValueError(f"config.eval.num_videos={n} but the latent shards hold {len(dataset)} "
                       "clips")
    clips = [dataset.example(i) for i in range(n)]
    return {k: np.stack([c[k] for c in clips]) for k in ("latent", "text")}
  batch = dataset.batch(2**31 - 1)
  if batch["latent"].shape[0] < n:
    raise ValueError(f"config.eval.num_videos={n} exceeds the batch size "
                     f"{batch['latent'].shape[0]}")
  return {k: v[:n] for k, v in batch.items()}


def run(config, workdir: str, log_fn=None, json_path: str = "") -> dict:
  """Every stage per ``config`` in ``workdir``; returns the report (also ``results/table.json``)."""
  log = log_fn or logging.info
  workdir = os.path.abspath(workdir)
  p = prepare_teacher(config, workdir, log)
  clock = p["clock"]
  try:
    state, last = stage_distill(config, workdir, p["graphdef"], p["model_cfg"], p["teacher"],
                                p["teacher_sh"], p["dataset"], p["mesh"], p["rules"], log)
  finally:
    if hasattr(p["dataset"], "close"):  # stops an EpochLoader's prefetch thread
      p["dataset"].close()
  clock.lap("distill")
  student = state.g_ema if (config.eval.use_ema and state.g_ema is not None) else state.g_params
  batch = eval_batch(config, p["dataset"])
  decode = distill_eval.make_decoder(p["tokenizer"])
  sensitivity = distill_eval.decoder_sensitivity(decode, batch["latent"])
  if sensitivity < distill_eval.MIN_DECODER_SENSITIVITY:
    log(f"WARNING: the decoder barely depends on its latent (mean |dec(x0) - dec(noise)| = "
        f"{sensitivity:.2f} gray levels): every sample decodes to about the same video, so the "
        "table cannot tell teacher and student apart; train the tokenizer longer")
  rows, videos = distill_eval.evaluate(eval_config(config), p["graphdef"], p["teacher"], student,
                                       batch, decode, p["mesh"], p["rules"], log)
  clock.lap("evaluate")
  results = os.path.join(workdir, "results")
  report = {
    "rows": rows,
    "stage_seconds": clock.wall,
    # Process CPU seconds per stage: on a shared, oversubscribed machine wall time mostly
    # measures the neighbours; CPU time (up to 2x wall on 2 cores) is this run's own cost.
    "stage_cpu_seconds": clock.cpu,
    "distill_last_metrics": last,
    "decoder": "tokenizer" if p["tokenizer"] is not None else "latent_preview (not a tokenizer)",
    "decoder_sensitivity": sensitivity,
    "eval_clips": "drawn from the distillation data (training clips)",
    "num_videos": int(batch["latent"].shape[0]),
    "device": f"{jax.devices()[0].device_kind} x {jax.device_count()}",
  }
  report["videos"] = save_videos(results, videos, config)
  runtime.write_report(report, os.path.join(results, "table.json"), json_path)
  log("\n" + format_table(rows))
  log("stage seconds (wall / cpu): " + ", ".join(
    f"{k} {clock.wall[k]:.1f} / {clock.cpu[k]:.1f}" for k in clock.wall))
  return report


def abstract_state(config):
  """Shapes of the teacher and the full distillation state, without allocating (eval_shape).

  Returns:
    ``{"teacher_params": int, "head_params": int, "state": abstract DistillState, "indices"}``.
  """
  tc = config.teacher  # no dataset: the shapes need only the model
  model_cfg = dit_config.get_preset(tc.model.preset, **adapt._clean(tc.model.overrides))
  graphdef, abstract = dit.init_abstract(model_cfg)
  _, heads_fn, _, indices, g_opt, d_opt, _ = build_distill(config, model_cfg, graphdef)
  init = dst.make_init_fn(heads_fn, g_opt, d_opt, config.ema.enabled)
  state = jax.eval_shape(init, jax.random.key(0), abstract)
  return {"teacher_params": dit.param_count(abstract),
          "head_params": dit.param_count(state.d_params), "state": state, "indices": indices}


def main(argv):
  del argv
  runtime.setup()
  f = flags.FLAGS
  report = run(f.config, runtime.run_workdir(f.workdir, "distill"),
               log_fn=lambda s: print(s, flush=True), json_path=f.json)
  print(json.dumps(report["stage_seconds"]), flush=True)


if __name__ == "__main__":
  define_flags()
  app.run(main)
