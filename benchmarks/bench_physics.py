"""State-only control-step throughput of a LIBERO task under alternative physics options.

  python benchmarks/bench_physics.py [--task libero_spatial/...] [--batches 1024,4096]

Each control step is 25 physics substeps of 2 ms with the OSC controller. The variants change only
solver options of the compiled model (cone, iterations, Jacobian layout), to see what the project
default costs; behaviour under each must still be validated against expert success before it is
adopted.
"""

from __future__ import annotations

import copy
import os
import time

import jax

# MJX on XLA-CPU needs this flag on jax 0.10 (mjx.md section 2); jax 0.11 (the GPU image) rejects
# it as unknown. Set before any backend is initialised.
if tuple(int(p) for p in jax.__version__.split(".")[:2]) < (0, 11):
  os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false"

import jax.numpy as jnp
import mujoco
from absl import app, flags
from mujoco import mjx

import mjx_envs
from mjx_envs.wrappers import VmapWrapper

_TASK = flags.DEFINE_string(
  "task", "libero_spatial/pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate",
  "Registered task.")
_BATCHES = flags.DEFINE_list("batches", None, "Batch sizes (default by backend).")
_STEPS = flags.DEFINE_integer("steps", 5, "Timed control steps per row.")


def _variants():
  def default(m):
    return m

  def pyramidal(m):
    m.opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    m.opt.impratio = 1.0
    return m

  def iters4(m):
    m.opt.iterations, m.opt.ls_iterations = 4, 4
    return m

  def dense(m):
    m.opt.jacobian = mujoco.mjtJacobian.mjJAC_DENSE
    return m

  return {"default": default, "pyramidal": pyramidal, "iterations=4": iters4, "dense-jacobian": dense}


def main(argv):
  del argv
  gpu = jax.default_backend() == "gpu"
  batches = [int(b) for b in (_BATCHES.value or (["1024", "4096", "8192"] if gpu else ["1", "16", "64"]))]
  print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), task {_TASK.value}")
  env = mjx_envs.load(_TASK.value, render_cameras=())
  base_model = env._mj_model  # pylint: disable=protected-access
  print(f"{'variant':<16} {'batch':>6} {'ms/step':>9} {'steps/s':>10}")
  for name, fn in _variants().items():
    m = fn(copy.copy(base_model))
    env._mjx_model = mjx.put_model(m)  # pylint: disable=protected-access
    venv = VmapWrapper(env)
    reset, step = jax.jit(venv.reset), jax.jit(venv.step)
    for b in batches:
      try:
        s = reset(jax.random.split(jax.random.key(0), b))
        a = 0.3 * jax.random.uniform(jax.random.key(1), (b, 7), minval=-1, maxval=1)
        s = step(s, a)
        jax.block_until_ready(s)
        t = time.perf_counter()
        for _ in range(_STEPS.value):
          s = step(s, a)
        jax.block_until_ready(s)
        dt = (time.perf_counter() - t) / _STEPS.value
        print(f"{name:<16} {b:>6} {dt * 1e3:>9.2f} {b / dt:>10.0f}", flush=True)
      except Exception as e:  # noqa: BLE001 - keep the table going (OOM etc.)
        print(f"{name:<16} {b:>6} error: {str(e).splitlines()[0][:80]}", flush=True)


if __name__ == "__main__":
  app.run(main)
