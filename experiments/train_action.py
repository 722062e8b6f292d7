"""Training the in-context conditioned action model, then scoring it in closed loop.

  python -m experiments.train_action [--config experiments/configs/train_action.py:VARIANT]
      [--workdir DIR] [--json FILE]

With no arguments it runs the ``cpu`` variant in ``runs/act_default``; each stage reuses its
output in the workdir when present:

  collect/          scripted-expert demos (only without ``data.path`` and world-model demos)
  imagination/      the world model's imagined keyframes of every demo (source world_model),
                    generated once from each demo's first frame and instruction
  ckpt/, tb/        the action model (``d4m_jax.training.trainer``; resumes)
  act_model.json    the model card: ActConfig, normaliser, text encoder, world model
  eval.json         the closed-loop LIBERO table of the trained policy (``eval.trials`` > 0)

The same workdir is what ``python -m experiments.evaluate --policy d4m --checkpoint DIR`` loads.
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
import numpy as np  # noqa: E402

from d4m_jax import sharding as shd  # noqa: E402
from d4m_jax.act import config as act_config  # noqa: E402
from d4m_jax.act import dataset as act_data  # noqa: E402
from d4m_jax.act import imagination  # noqa: E402
from d4m_jax.act import train as act_train  # noqa: E402
from d4m_jax.data import episodes as episodes_lib  # noqa: E402
from d4m_jax.data import loader as loader_lib  # noqa: E402
from d4m_jax.training import checkpoint as ckpt_lib  # noqa: E402
from d4m_jax.training import trainer  # noqa: E402
from experiments import act_policy, runtime  # noqa: E402


def define_flags() -> None:
  """Registers --config, --workdir and --json, only when run as a program."""
  config_flags.DEFINE_config_file(
    "config", os.path.join(os.path.dirname(__file__), "configs", "train_action.py"),
    "Experiment config.")
  flags.DEFINE_string("workdir", "runs/act_default", "Run directory (stages are reused).")
  flags.DEFINE_string("json", "", "Also write the report here.")


# --- World model -------------------------------------------------------------------------------


def world_model_spec(dir: str, weights: str = "g_ema", sampler: str = "student",  # noqa: A002
                     num_steps: int = 4) -> dict | None:
  """What the card records about the world model in ``dir`` (``config.world_model``'s fields), or
  None when ``dir`` holds no distilled model.

  Reads the distillation checkpoint's stored experiment config for the frames the world model
  makes (keyframes, resolution) and its text encoder.
  """
  if not dir:
    return None
  root = os.path.abspath(dir)
  ckpt_dir = os.path.join(root, "distill", "ckpt")
  tok_dir = os.path.join(root, "tokenizer")
  if not (os.path.isdir(ckpt_dir) and os.path.isdir(tok_dir)):
    return None
  with ckpt_lib.CheckpointManager(ckpt_dir, async_save=False) as mngr:
    if mngr.latest_step() is None:
      return None
    dcfg = mngr.restore_metadata(None).get("config") or {}
  try:
    p, tok = dcfg["pretokenize"], dcfg["tokenizer"]["data"]
  except KeyError as e:
    raise ValueError(f"{ckpt_dir}: the checkpoint's config lacks {e}; is {root} an "
                     "experiments.distill workdir?") from None
  return {
    "dir": root, "tokenizer_dir": tok_dir, "dit_dir": os.path.join(root, "distill"),
    "weights": weights, "sampler": sampler, "num_steps": int(num_steps),
    "num_frames": int(p["num_keyframes"]), "resolution": [int(tok["height"]), int(tok["width"])],
    "text": {"kind": "hash", "length": int(p["text_length"]), "dim": int(p["text_dim"])},
    "demos": os.path.join(root, "collect", dcfg.get("collect", {}).get("suite", "")),
  }


def resolve_source(config, wm: dict | None) -> str:
  source = config.imagination.source
  if source == "auto":
    return "world_model" if wm is not None else "oracle"
  if source not in ("world_model", "oracle", "none"):
    raise ValueError(f"config.imagination.source must be auto, world_model, oracle or none, "
                     f"got {source!r}")
  if source == "world_model" and wm is None:
    raise FileNotFoundError(f"config.imagination.source = world_model, but "
                            f"{config.world_model.dir!r} holds no distilled world model "
                            "(tokenizer/ and distill/ckpt/ of an experiments.distill run)")
  return source


# --- Stages ------------------------------------------------------------------------------------


def stage_data(config, workdir: str, wm: dict | None, log) -> str:
  """The demo directory: ``data.path``, else the world model's own demos, else collected here."""
  if config.data.path:
    return config.data.path
  if wm is not None and os.path.isdir(wm["demos"]):
    log(f"[data] the world model's demos {wm['demos']}")
    return wm["demos"]
  from experiments import distill  # pylint: disable=import-outside-toplevel

  return distill.stage_collect(config, workdir, log)


def stage_imagination(config, workdir: str, cfg, episodes, wm: dict, log):
  """The imagined keyframes of every demo, generated once (resumable) in ``workdir/imagination``."""
  out = os.path.join(workdir, "imagination")
  imaginer = act_policy.imaginer_from_spec(wm, cfg)
  encoder = act_policy.make_text_encoder(wm["text"])
  languages = sorted({i.language for i in episodes.infos})
  text = dict(zip(languages, np.asarray(encoder.encode(languages))))
  producer = {k: wm[k] for k in ("dit_dir", "weights", "sampler", "num_steps")}
  t0 = time.perf_counter()
  imagination.build_imagination_cache(
    episodes, imaginer, text, out, config.imagination.batch_size, cfg, producer=producer,
    seed=config.imagination.seed, log=log)
  log(f"[imagination] {out} ready in {time.perf_counter() - t0:.1f}s")
  return imagination.ImaginationCache(out, episodes, cfg)


def build(config, workdir: str, log):
  """Model config, data and everything ``trainer.train`` needs, plus the model card."""
  wm = world_model_spec(**config.world_model)
  source = resolve_source(config, wm)
  if source == "none":
    # In the config itself: it is stored with every checkpoint, and exporting the run rebuilds
    # the model from it (d4m_jax.export.families.ACT).
    config.model.overrides.use_imagination = False
  overrides = {k: tuple(v) if isinstance(v, list) else v
               for k, v in config.model.overrides.to_dict().items() if v is not None}
  cfg = act_config.get_config(config.model.preset, **overrides)
  if config.text.dim != cfg.text_dim:
    raise ValueError(f"config.text.dim {config.text.dim} != the model's text_dim {cfg.text_dim}")
  data_dir = stage_data(config, workdir, wm, log)
  episodes = episodes_lib.open_episodes(data_dir)
  train_ids, val_ids = act_data.split_episodes(episodes, config.data.val_fraction,
                                               config.data.seed)
  norm = act_data.fit_normalizer(episodes, train_ids)
  if source == "world_model":
    imagined = stage_imagination(config, workdir, cfg, episodes, wm, log)
  elif source == "oracle":
    imagined = act_data.OracleKeyframes(episodes, cfg)
  else:
    imagined = None
  text_spec = {"kind": config.text.kind, "length": int(config.text.length),
               "dim": int(config.text.dim)}
  encoder = act_policy.make_text_encoder(text_spec)
  make = lambda ids: act_data.ActionDataset(  # noqa: E731
    episodes, cfg, norm, imagined, encoder, episode_ids=ids,
    cache_episodes=config.data.cache_episodes)
  train_set = make(train_ids)
  mesh = shd.make_mesh(shd.MeshConfig(**config.mesh.to_dict()))
  rules = shd.DEFAULT_RULES
  pieces = act_train.build_training(cfg, act_train.default_optim_config(
    lr=config.optim.lr, weight_decay=config.optim.weight_decay, clip_norm=config.optim.clip_norm))
  loader = loader_lib.EpochLoader(train_set, config.data.batch_size, seed=config.data.seed,
                                  mesh=mesh, rules=rules, batch_logical=pieces.batch_logical,
                                  prefetch=config.data.prefetch)
  eval_batch = None
  if val_ids:
    val_set = make(val_ids)
    # A fixed validation batch spread over the held-out demos (ACT selects by validation loss).
    rows = np.linspace(0, len(val_set) - 1, config.data.batch_size).astype(int)
    examples = [val_set.example(int(i)) for i in rows]
    eval_batch = {k: np.stack([e[k] for e in examples]) for k in examples[0]}
  card = {
    "preset": config.model.preset,
    "act_config": act_config.config_to_dict(cfg),
    "normalizer": norm.to_json(),
    "text": text_spec,
    "imagination": {"source": source, "world_model": wm if source == "world_model" else None},
    "data": {"path": os.path.abspath(data_dir), "train_demos": len(train_ids),
             "val_demos": len(val_ids), "samples": len(train_set)},
  }
  log(f"[train] {len(train_ids)} train / {len(val_ids)} val demos, {len(train_set)} samples; "
      f"imagination {source}; ActConfig {config.model.preset}: "
      f"{sum(x.size for x in jax.tree.leaves(act_train.model_lib.init_abstract(cfg)[1])):,} "
      "parameters")
  return cfg, pieces, loader, eval_batch, mesh, rules, card, episodes


def stage_train(config, workdir: str, log) -> tuple[dict, dict]:
  cfg, pieces, loader, eval_batch, mesh, rules, card, episodes = build(config, workdir, log)
  try:
    last = trainer.train(
      workdir=workdir, config=trainer.TrainerConfig(**config.trainer.to_dict()), mesh=mesh,
      rules=rules, init_fn=pieces.init_fn, optimizer=pieces.optimizer, step_fn=pieces.step_fn,
      dataset=loader, batch_logical=pieces.batch_logical, config_dict=config.to_dict(),
      eval_fn=pieces.eval_fn if eval_batch is not None else None, eval_batch=eval_batch,
      log_fn=log)
  finally:
    loader.close()
    episodes.close()
  act_policy.write_card(workdir, card)
  return card, last


def stage_eval(config, workdir: str, log) -> dict | None:
  """The closed-loop LIBERO table of the trained policy (``experiments.evaluate``)."""
  e = config.eval
  if e.trials <= 0:
    return None
  from experiments import evaluate  # pylint: disable=import-outside-toplevel

  argv = eval_argv(config, workdir) + [
    "--reimagine_every", str(e.reimagine_every), "--videos", os.path.join(workdir, "videos"),
    "--num_videos", "1"]
  return evaluate.run(evaluate.parse_args(argv))


def eval_argv(config, workdir: str) -> list[str]:
  """``experiments.evaluate`` flags scoring the model of ``workdir`` per ``config.eval``."""
  e = config.eval
  card = act_policy.read_card(workdir)
  argv = ["--suite", e.suite, "--policy", "d4m", "--checkpoint", workdir, "--trials",
          str(e.trials), "--image_size", str(card["act_config"]["image_size"]), "--json",
          os.path.join(workdir, "eval.json")]
  if e.tasks:
    argv += ["--tasks", e.tasks]
  if e.batch_size:
    argv += ["--batch_size", str(e.batch_size)]
  return argv


def run(config, workdir: str, log_fn=None, json_path: str = "") -> dict:
  """Every stage; returns the report (also ``workdir/report.json``)."""
  log = log_fn or logging.info
  workdir = os.path.abspath(workdir)
  t0 = time.perf_counter()
  card, last = stage_train(config, workdir, log)
  t_train = time.perf_counter() - t0
  out = stage_eval(config, workdir, log)
  report = {"card": card, "last_metrics": last, "train_seconds": round(t_train, 1),
            "eval_seconds": round(time.perf_counter() - t0 - t_train, 1),
            "eval": None if out is None else {
              "success_rate": out["overall"]["success_rate"],
              "suites": {k: v["success_rate"] for k, v in out["suites"].items()},
              "wall_time_s": out["wall_time_s"]},
            "device": f"{jax.devices()[0].device_kind} x {jax.device_count()}"}
  runtime.write_report(report, os.path.join(workdir, "report.json"), json_path)
  return report


def main(argv):
  del argv
  runtime.setup()
  f = flags.FLAGS
  report = run(f.config, runtime.run_workdir(f.workdir, "act"),
               log_fn=lambda s: print(s, flush=True), json_path=f.json)
  print(json.dumps({k: report[k] for k in ("train_seconds", "eval_seconds", "eval")}),
        flush=True)


if __name__ == "__main__":
  define_flags()
  app.run(main)
