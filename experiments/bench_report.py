"""One GPU benchmark report: DiT train MFU, teacher vs distilled sampling, env throughput, eval.

  python -m experiments.bench_report --out docs/bench_report.md          # GPU, real sizes
  python -m experiments.bench_report --parts dit,sampling --out /tmp/a.md
  python -m experiments.bench_report --parts env,eval --eval_suite libero_spatial
  python -m experiments.bench_report --smoke                              # CPU, tiny sizes (CI)

Parts (each imports the project's own benchmark code; one failing part is reported as an error
row and the rest still run):

* ``dit``: the full world-model train step (``experiments.bench_dit.bench_policy``): step time,
  MFU against 989 TFLOP/s, peak memory, next to ``memory_plan``'s prediction for the same step.
  Default: ``cosmos_2b``, 93 frames at 480p (24 x 54 x 96 latents), batch 1, ``save_attention``.
* ``sampling``: latency of one Video2World sample on one device, teacher (``sample_ab2``, 35
  steps, guidance 7, so 2 x 36 network evaluations) vs the distilled student
  (``sample_few_step``, 1 / 2 / 4 unguided steps) on a DiT of the same shape (random weights:
  latency depends only on shapes), one conditioning latent frame.
* ``env``: MJX control steps/s (``experiments.bench_env.bench_row``), state-only and with both
  128^2 cameras.
* ``eval``: wall time of a full closed-loop evaluation (``experiments.evaluate.run``, scripted
  expert, 50 trials per task) and its success rate.

Writes one markdown table (device named in its heading) to stdout and, with ``--out``,
atomically to a file. ``--smoke`` shrinks every part (tiny DiT, 2 worlds state-only, 1 task x 2
trials of 3 steps) so the report runs on a CPU.
"""

from __future__ import annotations

import argparse
import sys
import time

from mjx_envs import evaluation

evaluation.configure_cpu_xla_flags()  # before JAX initialises its backend (MJX on XLA-CPU)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from absl import flags  # noqa: E402
from flax import nnx  # noqa: E402

import mjx_envs  # noqa: E402
from d4m_jax import diffusion  # noqa: E402
from d4m_jax.data import atomic  # noqa: E402
from d4m_jax.models import dit, dit_config  # noqa: E402
from d4m_jax.training import memory_plan as mp  # noqa: E402
from d4m_jax.training import world_model_loss as wml  # noqa: E402
from experiments import bench_dit, bench_env  # noqa: E402
from experiments import evaluate as evaluate_cli  # noqa: E402

PARTS = ("dit", "sampling", "env", "eval")
STUDENT_STEPS = (1, 2, 4)


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog="python -m experiments.bench_report", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated subset of {PARTS}")
  p.add_argument("--smoke", action="store_true", help="tiny sizes for a CPU check")
  p.add_argument("--out", default="", help="also write the markdown here (atomically)")
  p.add_argument("--preset", default="cosmos_2b", help="DiT preset of the dit / sampling parts")
  p.add_argument("--remat", default="save_attention")
  p.add_argument("--batch", type=int, default=1)
  p.add_argument("--frames", type=int, default=24, help="latent frames (93 video frames)")
  p.add_argument("--height", type=int, default=54)
  p.add_argument("--width", type=int, default=96)
  p.add_argument("--text_tokens", type=int, default=512)
  p.add_argument("--steps", type=int, default=5, help="timed train steps")
  p.add_argument("--sample_repeats", type=int, default=1, help="timed samples per sampler")
  p.add_argument("--teacher_steps", type=int, default=35)
  p.add_argument("--env_task", default="libero_spatial/0")
  p.add_argument("--env_batches", default="4096,1024", help="worlds: state-only, cameras")
  p.add_argument("--eval_suite", default="all", help="suite of the eval part, or 'all'")
  p.add_argument("--eval_tasks", default="", help="task indices (default: every task)")
  p.add_argument("--eval_trials", type=int, default=50)
  p.add_argument("--eval_policy", default="expert")
  p.add_argument("--budget_s", type=float, default=3000.0, help="start no part after this long")
  args = p.parse_args(argv)
  args.parts = [x.strip() for x in args.parts.split(",") if x.strip()]
  unknown = set(args.parts) - set(PARTS)
  if unknown:
    p.error(f"--parts: unknown {sorted(unknown)}; choose from {PARTS}")
  if args.smoke:
    args.preset, args.batch, args.frames, args.height, args.width = "tiny", 1, 4, 8, 8
    args.text_tokens, args.steps, args.sample_repeats, args.teacher_steps = 8, 1, 1, 3
    args.env_batches, args.eval_suite, args.eval_tasks = "2,2", "libero_spatial", "0"
    args.eval_trials, args.eval_policy = 2, "noop"
  return args


def device_name() -> str:
  dev = jax.devices()[0]
  return f"{dev.device_kind} x{jax.device_count()} ({jax.default_backend()}), jax {jax.__version__}"


def _median_time(fn, repeats: int) -> float:
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    times.append(time.perf_counter() - t0)
  return float(np.median(times))


def _set_bench_dit_flags(args) -> None:
  """``bench_dit.bench_policy`` reads its settings from absl flags, registered on demand."""
  values = {
    "preset": args.preset, "remat": args.remat, "batch": args.batch, "frames": args.frames,
    "height": args.height, "width": args.width, "text_tokens": args.text_tokens,
    "steps": args.steps, "attention": "auto", "mu_dtype": "", "profile": "false",
  }
  if "profile" not in flags.FLAGS:  # not yet registered in this process
    bench_dit.define_flags()
  flags.FLAGS(["bench_dit"] + [f"--{k}={v}" for k, v in values.items()])


def dit_rows(args) -> list[tuple[str, str, str]]:
  """Times the train step through ``bench_dit``."""
  _set_bench_dit_flags(args)
  r = bench_dit.bench_policy(args.remat, print)
  cfg = dit_config.get_preset(args.preset, remat_policy=args.remat)
  impl = "cudnn" if jax.default_backend() == "gpu" else "xla"
  plan = mp.plan_memory(
    cfg, mp.mesh_for(jax.device_count(), context=1), mp.Workload(
      args.batch, args.frames, args.height, args.width, args.text_tokens), attention_impl=impl,
  )
  size = f"{r['params'] / 1e9:.2f}B" if r["params"] >= 1e8 else f"{r['params'] / 1e6:.2f}M"
  peak = "n/a (no allocator stats)" if np.isnan(r["peak_gib"]) else f"{r['peak_gib']:.1f} GiB"
  setting = (f"{args.preset}, {size} parameters, batch {args.batch}, latent {args.frames}x"
             f"{args.height}x{args.width} ({r['tokens']:,} tokens), remat {args.remat}")
  return [
    ("DiT train step", setting, f"{r['step_s']:.3f} s/step, {r['tokens_per_s']:,.0f} tokens/s"),
    ("DiT train MFU", "model FLOPs / 989 TFLOP/s",
     f"{100 * r['mfu']:.1f}% ({r['tflops_per_dev']:.1f} TFLOP/s/device)"),
    ("DiT train memory", "peak in use vs memory_plan total",
     f"{peak} measured, {plan.total / mp.GIB:.2f} GiB planned"),
  ]


def _dit_sampler_fns(args):
  cfg = dit_config.get_preset(args.preset)
  graphdef, _ = dit.init_abstract(cfg)
  init = jax.jit(lambda k: nnx.state(dit.DiT(cfg, rngs=nnx.Rngs(k)), nnx.Param))
  params = init(jax.random.key(0))
  shape = (args.batch, args.frames, args.height, args.width, cfg.in_channels)
  rng = np.random.default_rng(0)
  text_shape = (args.batch, args.text_tokens, cfg.crossattn_emb_channels)
  text = jnp.asarray(rng.standard_normal(text_shape), jnp.float32)
  latent = jnp.asarray(rng.standard_normal(shape), jnp.float32)
  noise = jnp.asarray(rng.standard_normal(shape), jnp.float32)
  return cfg, graphdef, params, text, latent, noise


def sampling_rows(args) -> list[tuple[str, str, str]]:
  """Teacher AB2 vs few-step student latency for one Video2World sample."""
  cfg, graphdef, params, text, latent, noise = _dit_sampler_fns(args)

  def x0_fns(params, text, latent):
    condition = diffusion.make_condition(latent, 1)
    cond = diffusion.make_x0_fn(wml.make_net_fn(graphdef, params, text), condition)
    # The negative prompt: zero text embeddings (as text dropout trains it).
    uncond_net = wml.make_net_fn(graphdef, params, jnp.zeros_like(text))
    uncond = diffusion.make_x0_fn(uncond_net, condition)
    return condition, cond, uncond

  @jax.jit
  def teacher(params, text, latent, noise):
    condition, cond, uncond = x0_fns(params, text, latent)
    schedule = diffusion.KarrasSchedule(num_steps=args.teacher_steps)
    return diffusion.sample_ab2(
      cond, uncond, noise, guidance=7.0, schedule=schedule, condition=condition
    )

  def student(n):
    @jax.jit
    def run(params, text, latent, noise, key):
      condition, cond, _ = x0_fns(params, text, latent)
      return diffusion.sample_few_step(cond, noise, key, num_steps=n, condition=condition)

    return run

  setting = f"{args.preset}, batch {args.batch}, latent {args.frames}x{args.height}x{args.width}"
  rows = []
  t0 = time.perf_counter()
  jax.block_until_ready(teacher(params, text, latent, noise))
  first = time.perf_counter() - t0
  teacher_s = _median_time(lambda: teacher(params, text, latent, noise), args.sample_repeats)
  evals = 2 * (args.teacher_steps + 1)
  rows.append((f"sampling: teacher AB2 {args.teacher_steps} steps, guidance 7", setting,
               f"{teacher_s:.3f} s/sample ({evals} DiT evaluations; first call {first:.1f} s)"))
  key = jax.random.key(3)
  for n in STUDENT_STEPS:
    fn = student(n)
    jax.block_until_ready(fn(params, text, latent, noise, key))
    s = _median_time(lambda: fn(params, text, latent, noise, key), args.sample_repeats)
    rows.append((f"sampling: distilled {n} step{'s' if n > 1 else ''}", setting,
                 f"{s:.3f} s/sample ({n} DiT evaluation{'s' if n > 1 else ''}), "
                 f"{teacher_s / s:.1f}x faster"))
  return rows


def env_rows(args) -> list[tuple[str, str, str]]:
  """State-only and two-camera control-step throughput of one MJX task."""
  suite, _, idx = args.env_task.partition("/")
  name = mjx_envs.list_tasks(suite)[int(idx or 0)]
  batches = [int(b) for b in args.env_batches.split(",")]
  steps, seconds = (2, 0.1) if args.smoke else (50, 3.0)
  # The camera program takes minutes to compile on a CPU; smoke runs time state-only steps.
  modes = ("state",) if args.smoke else ("state", "cameras")
  rows = []
  for mode, batch in zip(modes, batches):
    cams = bench_env.CAMERAS if mode == "cameras" else ()
    env = mjx_envs.load(name, image_size=128, render_cameras=cams)
    start = bench_env.reset_states(env, min(batch, env.num_init_states))
    r = bench_env.bench_row(env, start, batch, steps, seconds, "scan")
    what = "state only" if mode == "state" else "agentview + wrist 128^2"
    rows.append((f"env throughput ({what})", f"{args.env_task}, {batch:,} worlds",
                 f"{r['control_steps_per_s']:,.0f} control steps/s ({r['ms_per_batched_step']:.1f} "
                 f"ms / batched step{'' if r['finite'] else ', NON-FINITE worlds'})"))
  return rows


def eval_rows(args) -> list[tuple[str, str, str]]:
  """Wall time of the closed-loop evaluation protocol."""
  argv = ["--suite", args.eval_suite, "--policy", args.eval_policy,
          "--trials", str(args.eval_trials)]
  if args.eval_tasks:
    argv += ["--tasks", args.eval_tasks]
  if args.smoke:
    argv += ["--max_steps", "3", "--num_noop", "1"]
  out = evaluate_cli.run(evaluate_cli.parse_args(argv))
  trials, successes = out["overall"]["num_trials"], out["overall"]["num_successes"]
  setting = (f"{args.eval_suite}{' tasks ' + args.eval_tasks if args.eval_tasks else ''}, "
             f"{args.eval_trials} trials/task, policy {args.eval_policy}")
  return [("full evaluation", setting,
           f"{out['wall_time_s']:.1f} s wall, {successes}/{trials} successes "
           f"({100 * successes / max(trials, 1):.1f}%)")]


def markdown(device: str, rows: list[tuple[str, str, str]], smoke: bool) -> str:
  lines = [f"### d4m-jax benchmark report: {device}{' (smoke sizes)' if smoke else ''}", "",
           "| benchmark | setting | result |", "|---|---|---|"]
  lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
  return "\n".join(lines) + "\n"


def run(args) -> str:
  """Runs the selected parts; returns the markdown report (also written to ``--out``)."""
  device = device_name()
  print(f"device: {device}", flush=True)
  fns = {"dit": dit_rows, "sampling": sampling_rows, "env": env_rows, "eval": eval_rows}
  start, rows = time.perf_counter(), []
  for part in args.parts:
    if time.perf_counter() - start > args.budget_s:
      rows.append((part, "-", "skipped (--budget_s)"))
      continue
    t0, n_before = time.perf_counter(), len(rows)
    try:
      rows += fns[part](args)
    except Exception as e:  # noqa: BLE001 - one failing part must not lose the others
      oom = "RESOURCE_EXHAUSTED" in str(e)
      rows.append((part, "-", ("OOM: " if oom else "error: ") + str(e).splitlines()[0][:160]))
    # Each part's rows as they come: a run killed by a time limit still shows what it measured.
    for row in rows[n_before:]:
      print("| " + " | ".join(row) + " |", flush=True)
    print(f"part {part}: {time.perf_counter() - t0:.1f} s", flush=True)
    jax.clear_caches()
  report = markdown(device, rows, args.smoke)
  print(report, flush=True)
  if args.out:
    with atomic.atomic_path(args.out, suffix=".md") as tmp:
      with open(tmp, "w") as f:
        f.write(report)
    print(f"wrote {args.out}")
  return report


def main(argv=None) -> int:
  report = run(parse_args(argv))
  return 1 if "| error: " in report or "OOM: " in report else 0


if __name__ == "__main__":
  sys.exit(main())
