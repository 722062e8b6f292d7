"""Scripted-expert demonstrations of LIBERO-style MJX suites, written as LIBERO-layout HDF5.

  python -m experiments.collect --suite libero_spatial --episodes 50 --out data/mjx_libero
  python -m experiments.collect --suite all --episodes 100 --out data/mjx_libero --action_noise 0.05
  python -m experiments.collect --suite libero_object --tasks 0 --episodes 4 --out /tmp/d \
      --policy random --keep_failed --max_steps 20

`--episodes` is per task. Each task's demos go to `<out>/<suite>/<task>_demo.hdf5` (format:
docs/dataset_format.md); every chunk of `--batch_size` attempts runs in one vmapped batch
(LIBERO's protocol: 10 settle steps, then the policy until success or the step limit) and its
successful episodes are appended atomically. Re-running the same command resumes: tasks that
have their episodes are skipped, and attempts continue after the last one tried. A progress bar
counts kept episodes; the summary (per task: episodes, success rate, frames, size) is printed
and merged into `<out>/<suite>/collect_summary.json` (the last run's figures per task).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from mjx_envs import evaluation

evaluation.configure_cpu_xla_flags()  # before JAX initialises its backend

import jax  # noqa: E402
from tqdm import tqdm  # noqa: E402

import mjx_envs  # noqa: E402
from experiments import evaluate  # noqa: E402
from mjx_envs import rollout  # noqa: E402
from mjx_envs.data import collection, libero_hdf5  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog="python -m experiments.collect", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--suite", required=True, help="a registered suite, or 'all'")
  p.add_argument("--episodes", type=int, required=True, help="episodes to keep per task")
  p.add_argument("--out", required=True, help="dataset root directory")
  p.add_argument("--tasks", default="", help="comma-separated task indices (default: all)")
  p.add_argument("--policy", default="expert", help="expert | noop | random | module:function")
  p.add_argument("--batch_size", type=int, default=50, help="worlds per chunk (<= 128 on CPU)")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--max_steps", type=int, default=0, help="override the suite's step limit")
  p.add_argument("--num_noop", type=int, default=rollout.NUM_NOOP_STEPS)
  p.add_argument("--keep_failed", action="store_true", help="also store failed attempts")
  p.add_argument("--max_attempts", type=int, default=0, help="per task (default 4 x episodes)")
  p.add_argument("--action_noise", type=float, default=0.0,
                 help="std of Gaussian noise on the expert's arm actions")
  p.add_argument("--image_size", type=int, default=128)
  p.add_argument("--libero_image_convention", action="store_true",
                 help="store images upside down like LIBERO's HDF5 (attr 'opengl')")
  p.add_argument("--compression", default="gzip", choices=sorted(libero_hdf5.COMPRESSION))
  p.add_argument("--xla_cache", default="", help="persistent XLA compilation cache directory")
  args = p.parse_args(argv)
  if args.episodes < 1 or args.batch_size < 1:
    p.error("--episodes and --batch_size must be >= 1")
  if jax.default_backend() == "cpu" and args.batch_size > 128:
    p.error("--batch_size > 128 on CPU: a vmapped MJX step at B=256 deadlocked on XLA-CPU")
  return args


def format_summary(summaries: list[collection.TaskSummary]) -> str:
  """One row per task and a total row."""
  header = f"{'suite':<16} {'task':<58} {'episodes':>8} {'new':>5} {'success':>14} " \
           f"{'frames':>8} {'MiB':>8}"
  lines = [header, "-" * len(header)]
  for s in summaries:
    name = s.task if len(s.task) <= 58 else s.task[:55] + "..."
    rate = f"{s.successes}/{s.attempts} {100 * s.success_rate:5.1f}%" if s.attempts else "-"
    lines.append(f"{s.suite:<16} {name:<58} {s.episodes:>8} {s.new_episodes:>5} {rate:>14} "
                 f"{s.frames:>8} {s.bytes / 2**20:>8.1f}")
  att, ok = sum(s.attempts for s in summaries), sum(s.successes for s in summaries)
  rate = f"{ok}/{att} {100 * ok / max(att, 1):5.1f}%" if att else "-"
  lines.append(f"{'all':<16} {'':<58} {sum(s.episodes for s in summaries):>8} "
               f"{sum(s.new_episodes for s in summaries):>5} {rate:>14} "
               f"{sum(s.frames for s in summaries):>8} "
               f"{sum(s.bytes for s in summaries) / 2**20:>8.1f}")
  return "\n".join(lines)


def run(args: argparse.Namespace) -> list[collection.TaskSummary]:
  """Collects as the flags say; returns one summary per task."""
  if args.xla_cache:
    jax.config.update("jax_compilation_cache_dir", args.xla_cache)
  policies = rollout.PolicyPool(rollout.policy_factory(args.policy))
  cache = {}  # compiled rollouts shared by tasks of one structure (all of LIBERO-Spatial)
  chosen = [int(t) for t in args.tasks.split(",") if t.strip()]
  suites = evaluate.libero_suites() if args.suite == "all" else [args.suite]
  jobs = []
  for suite in suites:
    names = mjx_envs.list_tasks(suite)
    for i in chosen or range(len(names)):
      if not 0 <= i < len(names):
        raise IndexError(f"task index {i} is outside {suite}'s {len(names)} tasks")
      jobs.append((suite, i, names[i]))
  dev = jax.devices()[0]
  print(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}; {len(jobs)} tasks x "
        f"{args.episodes} episodes -> {args.out}", flush=True)
  start = time.perf_counter()
  summaries = []
  bar = tqdm(total=len(jobs) * args.episodes, unit="ep", dynamic_ncols=True)
  for suite, i, name in jobs:
    env = mjx_envs.load(name, render_cameras=("agentview", "wrist"), image_size=args.image_size,
                        libero_image_convention=args.libero_image_convention)
    path = libero_hdf5.demo_file_path(args.out, suite, env.unwrapped.task)
    have = libero_hdf5.read_progress(path)["num_demos"] if os.path.exists(path) else 0
    bar.update(min(have, args.episodes))
    bar.set_postfix_str(f"{suite} task {i}")
    tried = [0, 0]

    def on_chunk(kept, attempts, tried=tried):
      tried[0] += attempts
      tried[1] += kept
      bar.update(kept)
      bar.set_postfix_str(f"{suite} task {i}: kept {tried[1]}/{tried[0]} attempts")

    summary = collection.collect_task(
      env, policies(env), num_episodes=args.episodes, out_dir=args.out, policy_name=args.policy,
      task_id=i, batch_size=args.batch_size, seed=args.seed, max_steps=args.max_steps or None,
      num_noop=args.num_noop, keep_failed=args.keep_failed,
      max_attempts=args.max_attempts or None, action_noise=args.action_noise,
      compression=args.compression, on_chunk=on_chunk, cache=cache)
    if summary.episodes < args.episodes:
      bar.write(f"{suite} task {i}: only {summary.episodes}/{args.episodes} episodes after the "
                "attempt limit (raise --max_attempts)")
      bar.update(args.episodes - summary.episodes)  # keep the bar's total meaningful
    summaries.append(summary)
    _write_summary(args, suite, [s for s in summaries if s.suite == suite])
  bar.close()
  print(format_summary(summaries))
  print(f"done in {time.perf_counter() - start:.1f}s")
  return summaries


def _write_summary(args, suite: str, summaries: list[collection.TaskSummary]) -> None:
  """Updates `<out>/<suite>/collect_summary.json`: this run's tasks replace their old entries."""
  path = os.path.join(args.out, suite, "collect_summary.json")
  rows = {}
  if os.path.exists(path):
    with open(path) as f:
      rows = {r["task"]: r for r in json.load(f).get("tasks", [])}
  for s in summaries:
    rows[s.task] = {"task": s.task, "episodes": s.episodes, "new_episodes": s.new_episodes,
                    "attempts": s.attempts, "successes": s.successes,
                    "success_rate": s.success_rate, "frames": s.frames, "bytes": s.bytes,
                    "file": os.path.relpath(s.path, args.out)}
  evaluation.write_json(path, {"suite": suite, "policy": args.policy, "seed": args.seed,
                               "episodes_per_task": args.episodes, "tasks": list(rows.values())})


def main(argv=None) -> int:
  run(parse_args(argv))
  return 0


if __name__ == "__main__":
  sys.exit(main())
