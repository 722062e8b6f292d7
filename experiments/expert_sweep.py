"""Scripted-expert success sweep over a suite's fixed initial states, with failure diagnostics.

  python -m experiments.expert_sweep --suite libero_spatial --json runs/expert_spatial.json
  python -m experiments.expert_sweep --suite all --states 50
  python -m experiments.expert_sweep --suite libero_object --tasks 0,3 --states 8

Each task's initial states run as one vmapped batch under LIBERO's protocol
(`mjx_envs.rollout.make_rollout`: 10 settle steps, success latched at the first successful step,
220 / 280 policy steps). Tasks whose scenes share one compiled model and goal (all of
LIBERO-Spatial) share one env, expert and compiled rollout, so the suite compiles once. Besides the
success rate the table counts how the failures ended, from the recorded object trajectory:
  nan          the simulation produced NaN
  never_lifted the object never rose 2 cm above its start (grasp missed or slipped at once)
  held_at_end  still in the hand when time ran out (slow, or stuck before the place)
  off_target   lifted, then let go or dropped where the goal does not hold
`--json` writes per-task rates, failure counts and every trial's outcome (atomically).
`--solver_iterations N` raises the Newton iteration cap of the env's physics (default: the
arena's 8) for this process only: an A/B check of whether a failure is a contact blow-up of the
unconverged solver (see `mjx_envs.tasks.init_states`: the same cap ejected stacked objects while
settling in C MuJoCo). `--polish_iterations N` sets the CG polish after each Newton solve
(`mjx_envs.control.stepping.solve`; 0 turns it off, as before it existed).
The evaluation harness (`python -m experiments.evaluate --policy expert`) gives the same success
rates without the diagnostics.
"""

from __future__ import annotations

import argparse
import sys
import time

from mjx_envs import evaluation

evaluation.configure_cpu_xla_flags()  # before JAX initialises its backend

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import mjx_envs  # noqa: E402
from mjx_envs import experts, rollout  # noqa: E402
from mjx_envs.tasks import init_states, suites  # noqa: E402
from experiments import evaluate  # noqa: E402

LIFT_HEIGHT = 0.02  # m above the start height that counts as lifted
HELD_DISTANCE = 0.06  # m between the object origin and the grip site that counts as held
FAILURE_MODES = ("nan", "never_lifted", "held_at_end", "off_target")


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog="python -m experiments.expert_sweep", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--suite", required=True, help="a registered suite, or 'all'")
  p.add_argument("--tasks", default="", help="comma-separated task indices (default: all)")
  p.add_argument("--states", type=int, default=50, help="initial states per task (the first N)")
  p.add_argument("--seed", type=int, default=0, help="PRNG seed of resets and the expert")
  p.add_argument("--deterministic", action="store_true", help="expert without randomisation")
  p.add_argument("--json", default="", help="write the results here")
  p.add_argument("--xla_cache", default="", help="persistent XLA compilation cache directory")
  p.add_argument("--init_dir", default=init_states.INIT_DIR,
                 help="root of <suite>/<task>.npy initial states (e.g. a make_init_states --out)")
  p.add_argument("--solver_iterations", type=int, default=0,
                 help="Newton iteration cap of the physics (0: the env's own, 8)")
  p.add_argument("--polish_iterations", type=int, default=-1,
                 help="CG polish after each Newton solve (-1: the env's default, 0: none)")
  args = p.parse_args(argv)
  if jax.default_backend() == "cpu" and args.states > 128:
    p.error("--states > 128 on CPU: a vmapped MJX step at B=256 deadlocked on XLA-CPU")
  return args


def _record(expert):
  obj = f"privileged/{expert.spec.obj}_pos"

  def record(state, action):
    del action
    o = state.obs
    return {"obj": o[obj], "target": o["privileged/goal_target_pos"], "eef": o["eef_pos"]}

  return record


def diagnose(result: rollout.RolloutResult) -> dict[str, np.ndarray]:
  """Per-world failure mode from the records ("" for a success).

  Returns:
    {"mode": [B] str, "final_xy_error": [B] float}: the object's horizontal distance to the goal
    target at the end (the step of success for successful worlds).
  """
  rec = jax.tree.map(np.asarray, result.records)
  success = np.asarray(result.success)
  steps = np.asarray(result.steps)
  obj, eef, target = rec["obj"], rec["eef"], rec["target"]  # [T, B, 3]
  batch = success.shape[0]
  modes, errors = [], []
  for b in range(batch):
    n = max(int(steps[b]), 1)
    o, e, t = obj[:n, b], eef[:n, b], target[:n, b]
    errors.append(float(np.linalg.norm(o[-1, :2] - t[-1, :2])))
    if success[b]:
      modes.append("")
    elif not (np.all(np.isfinite(o)) and np.all(np.isfinite(e))):
      modes.append("nan")
    elif np.max(o[:, 2] - o[0, 2]) < LIFT_HEIGHT:
      modes.append("never_lifted")
    elif o[-1, 2] - o[0, 2] > LIFT_HEIGHT and np.linalg.norm(o[-1] - e[-1]) < HELD_DISTANCE:
      modes.append("held_at_end")
    else:
      modes.append("off_target")
  return {"mode": np.asarray(modes), "final_xy_error": np.asarray(errors)}


def _groups(suite: str, task_ids: list[int]):
  """Task indices grouped by shared compiled scene and goal (one env per group)."""
  groups: dict[tuple, list[int]] = {}
  names = suites.get_suite(suite).tasks
  for i in task_ids:
    scene, problem = suites.scene(suite, names[i]), suites.problem(suite, names[i])
    key = (id(scene.mj_model), tuple((p.name, p.args) for p in problem.goal))
    groups.setdefault(key, []).append(i)
  return list(groups.values())


def sweep_suite(suite: str, task_ids: list[int], states: int, seed: int,
                deterministic: bool, solver_iterations: int = 0,
                init_dir: str = init_states.INIT_DIR, polish_iterations: int = -1) -> list[dict]:
  """Runs the expert on the first `states` initial states of each task; returns per-task rows.

  `solver_iterations` > 0 overrides the Newton cap of the (process-wide cached) scene models;
  `polish_iterations` >= 0 the env's CG polish (`mjx_envs.control.stepping.solve`).
  """
  polish = {} if polish_iterations < 0 else {"solver_polish_iterations": polish_iterations}
  names = suites.get_suite(suite).tasks
  out = []
  for group in _groups(suite, task_ids):
    if solver_iterations > 0:
      suites.scene(suite, names[group[0]]).mj_model.opt.iterations = solver_iterations
    env = mjx_envs.load(f"{suite}/{names[group[0]]}", render_cameras=(), **polish)
    expert = experts.make_expert(env, randomize=not deterministic)
    fn = rollout.make_rollout(env, expert, max_steps=env.config.episode_length,
                              record=_record(expert))
    for i in group:
      t0 = time.time()
      table = init_states.load(init_states.path_for(suite, names[i], init_dir),
                               env.scene.state_size)
      n = min(states, table.shape[0])
      rows = jnp.asarray(table[:n], jnp.float32)
      result = fn(rows, jnp.arange(n, dtype=jnp.int32), jax.random.PRNGKey(seed + i))
      success = np.asarray(result.success)
      diag = diagnose(result)
      counts = {m: int(np.sum(diag["mode"] == m)) for m in FAILURE_MODES}
      row = {
        "suite": suite, "task_id": i, "task": names[i], "num_trials": n,
        "num_successes": int(success.sum()), "success_rate": float(success.mean()),
        "mean_steps_success": (float(np.asarray(result.steps)[success].mean())
                               if success.any() else None),
        "failures": counts, "wall_time_s": round(time.time() - t0, 1),
        "success": [bool(s) for s in success],
        "steps": [int(s) for s in np.asarray(result.steps)],
        "failure_mode": [str(m) for m in diag["mode"]],
        "final_xy_error": [round(float(e), 4) for e in diag["final_xy_error"]],
      }
      out.append(row)
      fails = ", ".join(f"{k} {v}" for k, v in counts.items() if v) or "-"
      print(f"{suite} {i:2d} {names[i][:60]:60s} {row['num_successes']:3d}/{n:<3d} "
            f"({100 * row['success_rate']:5.1f}%)  failures: {fails}  {row['wall_time_s']:.0f}s",
            flush=True)
  return out


def format_table(rows: list[dict]) -> str:
  lines = [f"{'suite':15s} {'id':>2s} {'task':60s} {'success':>9s} {'rate':>7s} "
           f"{'steps':>6s}  failures"]
  for r in rows:
    fails = ", ".join(f"{k} {v}" for k, v in r["failures"].items() if v) or "-"
    steps = f"{r['mean_steps_success']:.0f}" if r["mean_steps_success"] is not None else "-"
    lines.append(f"{r['suite']:15s} {r['task_id']:2d} {r['task'][:60]:60s} "
                 f"{r['num_successes']:4d}/{r['num_trials']:<4d} "
                 f"{100 * r['success_rate']:6.1f}% {steps:>6s}  {fails}")
  for suite in dict.fromkeys(r["suite"] for r in rows):
    sel = [r for r in rows if r["suite"] == suite]
    n, k = sum(r["num_trials"] for r in sel), sum(r["num_successes"] for r in sel)
    worst = min(r["success_rate"] for r in sel)
    lines.append(f"{suite:15s} all {k}/{n} = {100 * k / max(n, 1):.1f}% "
                 f"(worst task {100 * worst:.1f}%)")
  return "\n".join(lines)


def main(argv=None) -> int:
  args = parse_args(argv)
  if args.xla_cache:
    jax.config.update("jax_compilation_cache_dir", args.xla_cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
  suite_names = evaluate.libero_suites() if args.suite == "all" else [args.suite]
  rows = []
  for suite in suite_names:
    n_tasks = len(suites.get_suite(suite).tasks)
    ids = [int(t) for t in args.tasks.split(",") if t] if args.tasks else list(range(n_tasks))
    bad = [i for i in ids if not 0 <= i < n_tasks]
    if bad:
      print(f"--tasks {bad}: {suite} has tasks 0..{n_tasks - 1}", file=sys.stderr)
      return 2
    rows += sweep_suite(suite, ids, args.states, args.seed, args.deterministic,
                        args.solver_iterations, args.init_dir, args.polish_iterations)
  print(format_table(rows))
  if args.json:
    evaluation.write_json(args.json, {
      "backend": jax.default_backend(), "seed": args.seed, "deterministic": args.deterministic,
      "solver_iterations": args.solver_iterations or None, "init_dir": args.init_dir,
      "polish_iterations": None if args.polish_iterations < 0 else args.polish_iterations,
      "tasks": rows})
    print(f"wrote {args.json}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
