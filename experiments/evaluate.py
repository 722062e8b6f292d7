"""Batched closed-loop evaluation on LIBERO-style MJX suites (OpenVLA's protocol).

  python -m experiments.evaluate --suite libero_spatial --policy expert
  python -m experiments.evaluate --suite all --policy expert --trials 50 --json out.json \
      --videos runs/videos
  python -m experiments.evaluate --suite libero_object --policy noop --tasks 0,3 --trials 4
  python -m experiments.evaluate --suite libero_spatial --policy my_pkg.policies:make
  python -m experiments.evaluate --suite all --policy d4m --checkpoint runs/act_default

Every task runs all its trials in one vmapped batch: reset to initial state i, 10 settle steps
`[0, 0, 0, 0, 0, 0, -1]`, then the policy until its first success or the suite's step limit
(220 Spatial, 280 Object). Prints one line per task as it finishes and the per-task / per-suite
table at the end; `--json` writes every trial's outcome; `--videos` saves the first
`--num_videos` rollouts of each task as mp4 (agentview | wrist, upright, 20 fps).

`--policy` is "expert" (privileged-state scripted expert), "noop", "random", "d4m" (the trained
Say-Dream-Act policy of an `experiments.train_action` workdir, `--checkpoint DIR`: the world model
imagines each episode from its first frame and instruction, the action model acts on it), or
"package.module:function" where `function(env)` returns `fn(obs, key) -> action` or a
`mjx_envs.rollout.Policy`. Cameras in the observations: none for the built-in policies (videos
are rendered separately), both for a custom policy; `--cameras` overrides.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from mjx_envs import evaluation

evaluation.configure_cpu_xla_flags()  # before JAX initialises its backend

import jax  # noqa: E402

import mjx_envs  # noqa: E402
from mjx_envs import rollout  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog="python -m experiments.evaluate", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--suite", required=True, help="a registered suite, or 'all'")
  p.add_argument("--policy", default="expert", help="expert | noop | random | module:function")
  p.add_argument("--trials", type=int, default=50, help="episodes per task (init state i mod N)")
  p.add_argument("--tasks", default="", help="comma-separated task indices (default: all)")
  p.add_argument("--json", default="", help="write the results here")
  p.add_argument("--videos", default="", help="directory for rollout videos")
  p.add_argument("--num_videos", type=int, default=2, help="videos per task (first trials)")
  p.add_argument("--video_size", type=int, default=128, help="square side per camera in videos")
  p.add_argument("--max_steps", type=int, default=0, help="override the suite's step limit")
  p.add_argument("--num_noop", type=int, default=rollout.NUM_NOOP_STEPS)
  p.add_argument("--seed", type=int, default=7, help="OpenVLA's eval seed")
  p.add_argument("--batch_size", type=int, default=0, help="worlds per batch (0: 128 CPU, 1024)")
  p.add_argument("--cameras", default="auto", help="auto | none | comma list (agentview,wrist)")
  p.add_argument("--image_size", type=int, default=128)
  p.add_argument("--libero_image_convention", action="store_true",
                 help="observations upside down, as LIBERO's raw images")
  p.add_argument("--xla_cache", default="", help="persistent XLA compilation cache directory")
  d = p.add_argument_group("--policy d4m (a trained experiments.train_action workdir)")
  d.add_argument("--checkpoint", default="", help="the train_action workdir")
  d.add_argument("--reimagine_every", type=int, default=0,
                 help="re-imagine from the current frame every K steps (0: once, at reset)")
  d.add_argument("--wm_sampler", default="", help="override the world model's sampler: "
                 "student | teacher")
  d.add_argument("--wm_steps", type=int, default=0, help="override its sampling steps")
  d.add_argument("--oracle_demos", default="",
                 help="collected expert demos: imagine with their keyframes (oracle ablation)")
  d.add_argument("--no_ensemble", action="store_true",
                 help="run each chunk open loop instead of ACT's temporal ensembling")
  args = p.parse_args(argv)
  if args.policy == "d4m" and not args.checkpoint:
    p.error("--policy d4m needs --checkpoint DIR (an experiments.train_action workdir)")
  if args.batch_size and jax.default_backend() == "cpu" and args.batch_size > 128:
    p.error("--batch_size > 128 on CPU: a vmapped MJX step at B=256 deadlocked on XLA-CPU")
  return args


def _cameras(args) -> tuple[str, ...]:
  if args.cameras == "auto":
    return () if args.policy in rollout.BUILTIN_POLICIES else ("agentview", "wrist")
  return () if args.cameras == "none" else tuple(c for c in args.cameras.split(",") if c)


# `--suite all`: the four LIBERO suites the paper reports (other registered suites, e.g. the
# colour-referring one, are evaluated by name).
LIBERO_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")


def libero_suites() -> list[str]:
  """What ``--suite all`` means: the registered LIBERO suites, in the paper's order."""
  return [s for s in LIBERO_SUITES if s in mjx_envs.list_suites()]


def _suites(name: str) -> list[str]:
  return libero_suites() if name == "all" else [name]


def _factory(args):
  """`factory(env) -> policy` for --policy (the trained d4m policy loads its checkpoint)."""
  if args.policy != "d4m":
    return rollout.policy_factory(args.policy)
  from experiments import act_policy  # pylint: disable=import-outside-toplevel

  factory = act_policy.make_factory(
    args.checkpoint, reimagine_every=args.reimagine_every, max_steps=args.max_steps,
    sampler=args.wm_sampler or None, num_steps=args.wm_steps or None,
    ensemble=not args.no_ensemble, oracle_demos=args.oracle_demos)
  print(act_policy.describe(factory), flush=True)
  return factory


def _save_videos(directory: str, result: evaluation.TaskResult) -> list[str]:
  paths = []
  for v in result.videos:
    outcome = "success" if v.success else "failure"
    path = os.path.join(directory, result.suite,
                        f"{result.task_id:02d}_{result.task}__init{v.init_index:02d}_{outcome}.mp4")
    evaluation.write_video(path, v.frames)
    paths.append(path)
  return paths


def run(args: argparse.Namespace) -> dict:
  """Evaluates as the flags say; returns the JSON-ready results (also written with --json)."""
  if args.xla_cache:
    jax.config.update("jax_compilation_cache_dir", args.xla_cache)
  tasks = [int(t) for t in args.tasks.split(",") if t.strip()] or None
  factory = _factory(args)
  overrides = {"render_cameras": _cameras(args), "image_size": args.image_size,
               "libero_image_convention": args.libero_image_convention}
  dev = jax.devices()[0]
  print(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}; policy "
        f"{args.policy}, {args.trials} trials per task, cameras {overrides['render_cameras']}",
        flush=True)

  def report(r: evaluation.TaskResult) -> None:
    steps = "" if r.mean_steps_success is None else f", {r.mean_steps_success:.1f} steps"
    print(f"  {r.suite} {r.task_id:2d} {r.task}: {r.num_successes}/{r.num_trials} "
          f"({100 * r.success_rate:.1f}%{steps}) in {r.wall_time_s:.1f}s", flush=True)
    if args.videos:
      for path in _save_videos(args.videos, r):
        print(f"    video {path}", flush=True)

  start = time.perf_counter()
  results = []
  for suite in _suites(args.suite):
    results.append(evaluation.evaluate_suite(
      suite, factory, tasks=tasks, env_overrides=overrides, on_task=report, trials=args.trials,
      max_steps=args.max_steps or None, num_noop=args.num_noop, seed=args.seed,
      batch_size=args.batch_size or None, video_worlds=args.num_videos if args.videos else 0,
      video_size=args.video_size))
  print(evaluation.format_table(results))
  wall = time.perf_counter() - start
  n = sum(r.num_trials for r in results)
  print(f"wall time {wall:.1f}s for {n} episodes on {dev.device_kind} ({dev.platform})",
        flush=True)
  out = evaluation.results_to_json(
    results, num_noop=args.num_noop, policy=args.policy, trials=args.trials, seed=args.seed,
    device=f"{dev.device_kind} ({dev.platform})", jax_version=jax.__version__,
    cameras=list(overrides["render_cameras"]), wall_time_s=round(wall, 2),
    **({"checkpoint": os.path.abspath(args.checkpoint)} if args.checkpoint else {}))
  if args.json:
    evaluation.write_json(args.json, out)
    print(f"wrote {args.json}")
  return out


def main(argv=None) -> int:
  run(parse_args(argv))
  return 0


if __name__ == "__main__":
  sys.exit(main())
