"""Action-model train-step throughput: compile time, ms per step, samples/s and peak memory.

  python benchmarks/bench_act.py                       # act_base, batch 16, bf16 and fp32
  python benchmarks/bench_act.py --preset small --batch_size 64 --steps 50

One row per activation dtype; the step is the sharded, donated train step of
``d4m_jax.act.train`` on random contract batches (``train.example_batch``) over all local
devices (batch split over fsdp). Peak memory is the device allocator's peak (0 on CPU).
"""

from __future__ import annotations

import argparse
import time

import jax

from d4m_jax import sharding as shd
from d4m_jax.act import config as act_config
from d4m_jax.act import train as act_train


def bench(preset: str, dtype: str, batch_size: int, steps: int) -> dict:
  mesh = shd.make_mesh(shd.MeshConfig(data=1, fsdp=-1))
  rules = shd.DEFAULT_RULES
  cfg = act_config.get_config(preset, dtype=dtype)
  state, shardings, _, pieces = act_train.init_train_state(cfg, None, mesh, rules,
                                                           jax.random.key(0))
  host = act_train.example_batch(cfg, batch_size)
  step = act_train.build_train_step(pieces, shardings, mesh, rules,
                                    {k: v.shape for k, v in host.items()})
  batch = {k: jax.device_put(v, shd.named_sharding((shd.BATCH,), mesh, rules, v.shape))
           for k, v in host.items()}
  t0 = time.perf_counter()
  state, metrics = step(state, batch, jax.random.key(1))
  jax.block_until_ready(metrics)
  compile_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  for _ in range(steps):
    state, metrics = step(state, batch, jax.random.key(1))
  jax.block_until_ready(metrics)
  per_step = (time.perf_counter() - t0) / steps
  stats = jax.devices()[0].memory_stats() or {}
  return {"preset": preset, "dtype": dtype, "batch": batch_size, "compile_s": compile_s,
          "ms_per_step": 1e3 * per_step, "samples_per_s": batch_size / per_step,
          "peak_gib": stats.get("peak_bytes_in_use", 0) / 2**30}


def main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--preset", default="act_base", choices=sorted(act_config.PRESETS))
  p.add_argument("--batch_size", type=int, default=16)
  p.add_argument("--steps", type=int, default=20)
  p.add_argument("--dtypes", default="bfloat16,float32")
  args = p.parse_args(argv)
  dev = jax.devices()[0]
  print(f"device: {dev.device_kind} x {jax.device_count()}, jax {jax.__version__}")
  print(f"{'preset':10}{'dtype':10}{'B':>5}{'compile s':>11}{'ms/step':>10}{'samples/s':>11}"
        f"{'peak GiB':>10}")
  for dtype in args.dtypes.split(","):
    r = bench(args.preset, dtype, args.batch_size, args.steps)
    print(f"{r['preset']:10}{r['dtype']:10}{r['batch']:>5}{r['compile_s']:>11.1f}"
          f"{r['ms_per_step']:>10.1f}{r['samples_per_s']:>11.1f}{r['peak_gib']:>10.2f}",
          flush=True)


if __name__ == "__main__":
  main()
