"""Spatial-referring metrics (EC, RSR, ISR, TCR) of world models on the colour-referring suite.

  python -m experiments.referring_metrics --world_model runs/distill_default [--trials 10]
      [--models expert,teacher,student,untrained] [--json FILE] [--videos DIR]

For every task of the ``referring`` suite ("pick the {red, blue, yellow} block and place it in the
wooden box"; two-block scenes and the three-block out-of-distribution ones) and each of the first
``--trials`` initial states: the real first frame (agentview, after the settle steps, at the world
model's resolution) and the instruction go to each world model, which imagines the task; the
imagined keyframes are scored by ``d4m_jax.metrics.referring`` with a colour model fitted on the
real first frame's exact segmentation (the renderer's geom ids: robot, target, distractors, box,
table, floor). Models:

  expert     the scripted expert's real rollout, cut to the same keyframes: the metrics' sanity
             check (their TCR should match the expert's success).
  teacher    the adapted teacher DiT (``<world_model>/teacher``), 35-step AB2.
  student    the distilled student (``<world_model>/distill``, EMA), few-step.
  untrained  the same DiT at its random initialisation, teacher sampler: the floor.

Prints a table per scene (in / out of distribution) and writes every video's scores with --json.
"""

from __future__ import annotations

import argparse
import os
import time

from mjx_envs import evaluation

evaluation.configure_cpu_xla_flags()  # before JAX initialises its backend (MJX on CPU)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

import mjx_envs  # noqa: E402
from d4m_jax import video_files  # noqa: E402
from d4m_jax.act import imagination  # noqa: E402
from d4m_jax.data import keyframes  # noqa: E402
from d4m_jax.metrics import referring as ref  # noqa: E402
from d4m_jax.models import dit  # noqa: E402
from d4m_jax.tokenizer import saved  # noqa: E402
from experiments import act_policy, train_action  # noqa: E402
from mjx_envs import render, rollout  # noqa: E402
from mjx_envs.tasks import referring  # noqa: E402

MODELS = ("expert", "teacher", "student", "untrained")
EXTRA_CLASSES = ("table", "floor")  # labelled too, so they are not mistaken for the box / robot


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog="python -m experiments.referring_metrics", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--world_model", default="runs/distill_default",
                 help="an experiments.distill workdir")
  p.add_argument("--models", default=",".join(MODELS))
  p.add_argument("--trials", type=int, default=10, help="initial states per task")
  p.add_argument("--tasks", default="", help="comma-separated task indices (default: all)")
  p.add_argument("--student_steps", type=int, default=4)
  p.add_argument("--teacher_steps", type=int, default=35)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--json", default="")
  p.add_argument("--videos", default="", help="write GT-first-frame | imagined mp4s here")
  return p.parse_args(argv)


def class_map(m: mujoco.MjModel, spec: dict) -> tuple[list[str], np.ndarray, list[str]]:
  """(class names, geom id -> label [ngeom] (0: background), distractor class names)."""
  names = [ref.ROBOT, ref.TARGET]
  distractors = [f"distractor_{i}" for i in range(len(spec["distractors"]))]
  names += distractors + [ref.BOX, *EXTRA_CLASSES]
  label = np.zeros(m.ngeom, np.int32)
  geom = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
  robot = set(referring.robot_bodies(m))
  for g in range(m.ngeom):
    body = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[g])) or ""
    if body in robot:
      label[g] = 1 + names.index(ref.ROBOT)
  for g in spec["target"]["geoms"]:
    label[geom(g)] = 1 + names.index(ref.TARGET)
  for d, name in zip(spec["distractors"], distractors):
    for g in d["geoms"]:
      label[geom(g)] = 1 + names.index(name)
  for g in spec["box"]["geoms"]:
    label[geom(g)] = 1 + names.index(ref.BOX)
  for name, g in (("table", mjx_envs.arena.TABLE_GEOM), ("floor", mjx_envs.arena.FLOOR_GEOM)):
    if geom(g) >= 0:
      label[geom(g)] = 1 + names.index(name)
  return names, label, distractors


def expert_videos(env, rows: np.ndarray, renderer, num_frames: int, key) -> tuple:
  """First frames + segmentation and the expert's real rollouts cut to ``num_frames`` keyframes.

  Returns:
    ``(videos [B, K, H, W, 3] uint8, first_seg [B, H, W] geom ids, success [B])``.
  """
  from mjx_envs import experts  # pylint: disable=import-outside-toplevel

  draw = jax.jit(jax.vmap(lambda d: renderer.render_data(d)["rgb"][0]))
  r = rollout.Rollout(env, experts.make_expert(env),
                      max_steps=int(env.config.episode_length),
                      record=lambda state, action: draw(state.data))
  out = r(jnp.asarray(rows, jnp.float32), jnp.arange(len(rows), dtype=jnp.int32), key)
  frames = np.asarray(out.records)  # [T, B, H, W, 3]
  last = np.asarray(draw(out.final_state.data))
  videos = []
  for b, n in enumerate(np.asarray(out.steps)):
    clip = np.concatenate([frames[:n, b], last[b:b + 1]])
    videos.append(clip[keyframes.keyframe_indices(len(clip), num_frames, endpoint=True)])
  return np.stack(videos), np.asarray(out.success)


def first_frames(env, rows: np.ndarray, renderer, key):
  """The frames (and geom-id segmentation) the world model starts from: after the settle steps."""
  noop = lambda obs, k: jnp.broadcast_to(  # noqa: E731
    jnp.asarray(rollout.NOOP_ACTION), (obs["eef_pos"].shape[0], 7))
  r = rollout.Rollout(env, noop, max_steps=1, num_noop=rollout.NUM_NOOP_STEPS,
                      record=lambda state, action: jax.vmap(renderer.render_data)(state.data))
  out = r(jnp.asarray(rows, jnp.float32), jnp.arange(len(rows), dtype=jnp.int32), key)
  rec = jax.tree.map(lambda x: np.asarray(x[0]), out.records)  # the state before policy step 0
  return rec["rgb"][:, 0], rec["segmentation"][:, 0]


def load_imaginers(args, wm: dict, models) -> dict:
  """Imaginers of the requested world models (they share the tokenizer)."""
  base = dict(num_frames=wm["num_frames"], resolution=tuple(wm["resolution"]),
              num_imagined=wm["num_frames"], imagined_size=wm["resolution"][0])
  out = {}
  if "teacher" in models:
    cfg = imagination.ImaginerConfig(sampler="teacher", num_steps=args.teacher_steps, **base)
    out["teacher"] = imagination.Imaginer.from_dirs(
      wm["tokenizer_dir"], os.path.join(wm["dir"], "teacher"), cfg)
  if "student" in models:
    cfg = imagination.ImaginerConfig(sampler="student", num_steps=args.student_steps, **base)
    out["student"] = imagination.Imaginer.from_dirs(wm["tokenizer_dir"], wm["dit_dir"], cfg,
                                                    weights="g_ema")
  if "untrained" in models:
    from d4m_jax.export import checkpoints, families  # pylint: disable=import-outside-toplevel

    cfg = imagination.ImaginerConfig(sampler="teacher", num_steps=args.teacher_steps, **base)
    _, dit_cfg, _ = checkpoints.read_weights(wm["dit_dir"], families.get_family("dit"),
                                             weights="g_ema")
    # The upstream initialisation (zero output projections): what the DiT is before training.
    graphdef, params = nnx.split(dit.DiT(dit_cfg, rngs=nnx.Rngs(args.seed)), nnx.Param)
    out["untrained"] = imagination.Imaginer(saved.load_tokenizer(wm["tokenizer_dir"]),
                                            (graphdef, params), cfg)
  return out


def format_table(summary: dict) -> str:
  head = f"{'scene':<22}{'model':<12}{'EC':>6}{'RSR':>8}{'ISR':>8}{'TCR':>8}{'videos':>8}"
  lines = [head, "-" * len(head)]
  for scene, rows in summary.items():
    for model, m in rows.items():
      lines.append(f"{scene:<22}{model:<12}{m['EC']:>6.2f}{100 * m['RSR']:>7.1f}%"
                   f"{100 * m['ISR']:>7.1f}%{100 * m['TCR']:>7.1f}%{m['num_videos']:>8d}")
  return "\n".join(lines)


def run(args) -> dict:
  models = [m for m in args.models.split(",") if m]
  unknown = [m for m in models if m not in MODELS]
  if unknown:
    raise ValueError(f"unknown models {unknown}; known: {MODELS}")
  wm = train_action.world_model_spec(args.world_model)
  if wm is None and any(m != "expert" for m in models):
    raise FileNotFoundError(f"--world_model {args.world_model}: no distilled world model there")
  size = wm["resolution"][0] if wm else 64
  num_frames = wm["num_frames"] if wm else 9
  imaginers = load_imaginers(args, wm, models) if wm else {}
  encoder = act_policy.make_text_encoder(wm["text"]) if wm else None
  names = referring.tasks()
  chosen = [int(t) for t in args.tasks.split(",") if t.strip()] or range(len(names))
  key = jax.random.key(args.seed)
  per_video, scores = [], {}
  start = time.perf_counter()
  for i in chosen:
    task = names[i]
    spec = referring.referring_spec(task)
    env = mjx_envs.load(f"referring/{task}", render_cameras=())
    renderer = render.Renderer(env.mj_model, ("agentview",), size, size)
    rows = np.asarray(env.init_states)[np.arange(args.trials) % len(env.init_states)]
    first, seg = first_frames(env, rows, renderer, jax.random.fold_in(key, i))
    classes, label_of_geom, distractors = class_map(env.mj_model, spec)
    labels = np.where(seg >= 0, label_of_geom[np.maximum(seg, 0)], 0)
    videos = {}
    if "expert" in models:
      videos["expert"], success = expert_videos(env, rows, renderer, num_frames,
                                                jax.random.fold_in(key, 1000 + i))
    text = None if encoder is None else np.repeat(encoder.encode([spec["language"]]),
                                                  len(rows), 0)
    for name, imaginer in imaginers.items():
      videos[name] = np.asarray(imaginer(first, text, jax.random.fold_in(key, 2000 + i)))
    scene = "3 blocks (OOD)" if spec["out_of_distribution"] else "2 blocks"
    # One colour model per initial state, fitted on its real first frame, scores every model.
    colour_models = [ref.ColourModel.fit(first[b], labels[b], classes) for b in range(len(rows))]
    for model, vids in videos.items():
      for b, colour_model in enumerate(colour_models):
        # The real first frame replaces the model's frame 0 (its reconstruction of it).
        video = np.concatenate([first[b:b + 1], vids[b, 1:]])
        s = ref.score_video(video, colour_model, distractors)
        scores.setdefault(scene, {}).setdefault(model, []).append(s)
        per_video.append({"task": task, "init": int(b), "model": model, "ec": s.ec,
                          "rsr": s.rsr, "isr": s.isr, "tcr": s.tcr})
        if args.videos and b == 0:
          video_files.write_video_mp4(os.path.join(args.videos, model, f"{task}.mp4"), video, fps=4)
    if "expert" in models:
      per_video.append({"task": task, "model": "expert", "sim_success": success.tolist()})
    print(f"  {task}: {', '.join(f'{m} {ref.aggregate(scores[scene][m])}' for m in videos)}",
          flush=True)
  summary = {scene: {m: ref.aggregate(v) for m, v in rows.items()} for scene, rows in
             scores.items()}
  table = format_table(summary)
  print(table)
  report = {"summary": summary, "videos": per_video, "table": table,
            "wall_time_s": round(time.perf_counter() - start, 1),
            "world_model": args.world_model}
  if args.json:
    video_files.write_json(args.json, report)
  return report


def main(argv=None) -> int:
  run(parse_args(argv))
  return 0


if __name__ == "__main__":
  import sys

  sys.exit(main())
