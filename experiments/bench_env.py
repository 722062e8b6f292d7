"""Control-step throughput of the MJX LIBERO env (one control step = 25 physics substeps of 2 ms).

  python -m experiments.bench_env                    # device-default batches, state + cameras
  python -m experiments.bench_env --quick            # a short run (2 batch sizes, few steps)
  python -m experiments.bench_env --batches 1,256,4096 --modes state
  python -m experiments.bench_env --all_tasks --batches 1024 --modes state   # every task

Prints the device, then one row per (mode, batch size) as soon as it is measured: compile time,
control steps/s over the whole batch (= worlds x steps / s), physics steps/s (x 25) and the time
of one batched control step. Modes: `state` (no camera) and `cameras` (agentview + wrist RGB
rendered into the observations every control step, 128^2 by default, with shadows).

What is timed: `jit(lax.scan)` of `vmap(env.step)` over `--steps` steps with uniform random
actions in [-1, 1] (a fresh action per world and step), chained from call to call with the state
donated, after the ahead-of-time compile (reported) and one untimed warm-up call. `--loop rollout`
times the evaluation loop instead (`mjx_envs.rollout.Rollout.run`: policy, success latching and
per-world masking). `--polish_iterations N` sets the env's CG polish after each Newton solve (0:
MJX's Newton alone, as before the polish existed; `mjx_envs.control.stepping.solve`).
Worlds start from the task's initial states (world b from row b mod min(50, largest batch)),
reset once per mode by one compiled batched reset.

Batch sizes default to 1..4096 on GPU and 1..128 on CPU, where larger batches are refused (a
vmapped MJX step at B=256 deadlocked on XLA-CPU, shared/specs/mjx.md section 2). A row that
runs out of device memory prints OOM and skips the larger batches of its mode; `--budget_s`
stops starting rows after that many seconds. Targets on one H100: >= 50,000 control steps/s
state-only and >= 10,000 with both 128^2 cameras.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time

from mjx_envs import evaluation

evaluation.configure_cpu_xla_flags()  # before JAX initialises its backend

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import mjx_envs  # noqa: E402
from mjx_envs import rollout  # noqa: E402

GPU_BATCHES = (1, 16, 256, 1024, 4096)
CPU_BATCHES = (1, 8, 32, 128)
QUICK_GPU_BATCHES = (1, 1024)
QUICK_CPU_BATCHES = (1, 8)
CPU_MAX_BATCH = 128
CAMERAS = ("agentview", "wrist")


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog="python -m experiments.bench_env", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--suite", default="libero_spatial")
  p.add_argument("--task", type=int, default=0, help="task index in the suite")
  p.add_argument("--all_tasks", action="store_true", help="every task of the suite in turn")
  p.add_argument("--batches", default="", help="comma-separated batch sizes (default by device)")
  p.add_argument("--modes", default="state,cameras", help="state and/or cameras")
  p.add_argument("--image_size", type=int, default=128)
  p.add_argument("--steps", type=int, default=0,
                 help="control steps per timed call (default 50 GPU, 10 CPU, 5 quick)")
  p.add_argument("--seconds", type=float, default=0.0, help="min timed seconds per row (def. 3)")
  p.add_argument("--loop", default="scan", choices=("scan", "rollout"))
  p.add_argument("--quick", action="store_true", help="2 batch sizes, 5 steps, 0.5 s per row")
  p.add_argument("--budget_s", type=float, default=540.0, help="start no row after this long")
  p.add_argument("--xla_cache", default="", help="persistent XLA compilation cache directory")
  p.add_argument("--polish_iterations", type=int, default=-1,
                 help="CG polish after each Newton solve (-1: the env's default, 0: none); "
                      "see mjx_envs.control.stepping.solve")
  return p.parse_args(argv)


def _is_oom(e: Exception) -> bool:
  text = str(e)
  return "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower()


def reset_states(env, n: int):
  """Reset states of the task's first `n` initial states (one compiled batched reset)."""
  rows = np.asarray(env.init_states)[:n]
  reset = jax.jit(functools.partial(rollout.reset_batch, env))
  return reset(jnp.asarray(rows, jnp.float32), jnp.arange(rows.shape[0], dtype=jnp.int32),
               jax.random.PRNGKey(0))


def tile_states(state, batch: int):
  """`batch` worlds from a batch of n states: world b is world b mod n.

  Always new buffers (a gather), so donating the result never deletes `state`.
  """
  index = jnp.arange(batch) % state.reward.shape[0]
  return jax.tree.map(lambda x: x[index], state)


def _scan_program(env, steps: int):
  vstep = jax.vmap(env.step)

  def run(state, key):
    def body(s, k):
      a = jax.random.uniform(k, (s.reward.shape[0], env.action_size), jnp.float32, -1.0, 1.0)
      return vstep(s, a), None

    state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
    return state, jnp.int32(steps)

  return jax.jit(run, donate_argnums=0)


def _rollout_program(env, steps: int):
  r = rollout.Rollout(env, rollout.random_policy(env.action_size), max_steps=steps, num_noop=0)

  def run(state, key):
    out = r.loop(state, key)
    return out.final_state, out.num_policy_steps

  return jax.jit(run, donate_argnums=0)


def bench_row(env, start_state, batch: int, steps: int, seconds: float, loop: str) -> dict:
  """Times one (env, batch size) from `tile_states(start_state, batch)`.

  Returns:
    compile_s (lower + compile), steps_per_call, calls, control_steps_per_s,
    physics_steps_per_s, ms_per_batched_step, finite (no NaN/inf in the final qpos).
  """
  state = tile_states(start_state, batch)
  key = jax.random.PRNGKey(1)
  t0 = time.perf_counter()
  jitted = (_scan_program if loop == "scan" else _rollout_program)(env, steps)
  program = jitted.lower(state, key).compile()
  compile_s = time.perf_counter() - t0
  state, n = program(state, jax.random.fold_in(key, 0))  # warm-up, untimed
  jax.block_until_ready(state)
  done_steps, calls, t0 = 0, 0, time.perf_counter()
  while calls < 2 or time.perf_counter() - t0 < seconds:
    calls += 1
    state, n = program(state, jax.random.fold_in(key, calls))
    done_steps += int(n)
  jax.block_until_ready(state)
  elapsed = time.perf_counter() - t0
  finite = bool(np.isfinite(np.asarray(state.data.qpos)).all())
  rate = batch * done_steps / elapsed
  return {"compile_s": compile_s, "steps_per_call": steps, "calls": calls,
          "control_steps_per_s": rate, "physics_steps_per_s": rate * env.n_substeps,
          "ms_per_batched_step": 1e3 * elapsed / done_steps, "finite": finite}


def _fmt(task: str, mode: str, batch: int, row: dict) -> str:
  if "error" in row:
    return f"{task:<6} {mode:<8} {batch:>6}  {row['error']}"
  return (f"{task:<6} {mode:<8} {batch:>6} {row['compile_s']:>9.1f} {row['steps_per_call']:>6} "
          f"{row['control_steps_per_s']:>14,.0f} {row['physics_steps_per_s']:>15,.0f} "
          f"{row['ms_per_batched_step']:>10.2f} {'yes' if row['finite'] else 'NO':>6}")


def run(args: argparse.Namespace) -> list[dict]:
  """Runs the benchmark as the flags say; prints the table and returns its rows."""
  if args.xla_cache:
    jax.config.update("jax_compilation_cache_dir", args.xla_cache)
  cpu = jax.default_backend() == "cpu"
  if args.batches:
    batches = [int(b) for b in args.batches.split(",") if b.strip()]
  elif args.quick:
    batches = list(QUICK_CPU_BATCHES if cpu else QUICK_GPU_BATCHES)
  else:
    batches = list(CPU_BATCHES if cpu else GPU_BATCHES)
  if cpu and any(b > CPU_MAX_BATCH for b in batches):
    print(f"note: dropping batch sizes > {CPU_MAX_BATCH} on CPU (XLA-CPU deadlock at B=256)")
    batches = [b for b in batches if b <= CPU_MAX_BATCH]
  steps = args.steps or (5 if args.quick else 10 if cpu else 50)
  seconds = args.seconds or (0.5 if args.quick else 3.0)
  modes = [m for m in args.modes.split(",") if m]
  for m in modes:
    if m not in ("state", "cameras"):
      raise ValueError(f"--modes: unknown mode {m!r}; use state and/or cameras")
  names = mjx_envs.list_tasks(args.suite)
  tasks = range(len(names)) if args.all_tasks else [args.task]
  dev = jax.devices()[0]
  print(f"device: {dev.device_kind} ({dev.platform}), {len(jax.devices())} device(s), jax "
        f"{jax.__version__}; loop {args.loop}, {steps} steps per call, >= {seconds:g} s per row")
  header = (f"{'task':<6} {'mode':<8} {'batch':>6} {'compile_s':>9} {'steps':>6} "
            f"{'control st/s':>14} {'physics st/s':>15} {'ms/step':>10} {'finite':>6}")
  polish = {} if args.polish_iterations < 0 else {
    "solver_polish_iterations": args.polish_iterations}
  start, rows, header_printed = time.perf_counter(), [], False
  for t in tasks:
    for mode in modes:
      env = mjx_envs.load(names[t], image_size=args.image_size,
                          render_cameras=CAMERAS if mode == "cameras" else (), **polish)
      if not header_printed:
        info = env.unwrapped.scene.contact_report() if hasattr(env.unwrapped, "scene") else {}
        print(f"task {args.suite}/{t}: {names[t].split('/')[1]}; {info}")
        print(header + "\n" + "-" * len(header), flush=True)
        header_printed = True
      oom, start_state = False, None
      for b in batches:
        if oom or time.perf_counter() - start > args.budget_s:
          row = {"error": "skipped (larger batch OOM)" if oom else "skipped (--budget_s)"}
        else:
          try:
            if start_state is None:  # up to 50 distinct initial states, reset once per mode
              start_state = reset_states(env, min(max(batches), env.num_init_states))
            row = bench_row(env, start_state, b, steps, seconds, args.loop)
          except Exception as e:  # noqa: BLE001 - one failing row must not end the table
            oom = _is_oom(e)
            row = {"error": "OOM" if oom else f"error: {str(e).splitlines()[0][:120]}"}
        rows.append({"task": t, "mode": mode, "batch": b, **row})
        print(_fmt(str(t), mode, b, row), flush=True)
  print(f"total {time.perf_counter() - start:.1f}s")
  return rows


def main(argv=None) -> int:
  run(parse_args(argv))
  return 0


if __name__ == "__main__":
  sys.exit(main())
