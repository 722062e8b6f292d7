"""Regenerates the shipped initial states: `python -m mjx_envs.tasks.make_init_states`.

  python -m mjx_envs.tasks.make_init_states                       # every task of every suite
  python -m mjx_envs.tasks.make_init_states --suite libero_object \
      --task pick_up_the_milk_and_place_it_in_the_basket
  python -m mjx_envs.tasks.make_init_states --check               # regenerate in memory, compare

States are deterministic per (suite, task) (`init_states.task_seed`); files are written atomically.
`--check` exits with status 1 if a regenerated task differs from its file by more than `--atol`.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from mjx_envs.tasks import init_states, suites


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--suite", action="append", help="suite(s); default: all")
  parser.add_argument("--task", action="append", help="task name(s) within the suite(s)")
  parser.add_argument("--n", type=int, default=init_states.N_STATES, help="states per task")
  parser.add_argument("--out", default=init_states.INIT_DIR, help="root of <suite>/<task>.npy")
  parser.add_argument("--check", action="store_true", help="compare instead of writing")
  parser.add_argument("--atol", type=float, default=1e-6, help="--check tolerance")
  args = parser.parse_args(argv)

  names = args.suite or list(suites.SUITES)
  failures = 0
  for suite in names:
    tasks = suites.get_suite(suite).tasks
    for task in args.task or tasks:
      if task not in tasks:
        parser.error(f"unknown task {task!r} in {suite}; tasks: {list(tasks)}")
      t0 = time.time()
      scene = suites.scene(suite, task)
      states = init_states.generate(scene, suites.problem(suite, task), suite, task, args.n)
      path = init_states.path_for(suite, task, args.out)
      if args.check:
        ref = init_states.load(path, scene.state_size)
        err = np.abs(ref - states).max() if ref.shape == states.shape else np.inf
        ok = err <= args.atol
        failures += not ok
        print(f"{'ok  ' if ok else 'DIFF'} {suite}/{task}: max |diff| {err:.2e}")
      else:
        init_states.save(path, states)
        print(f"wrote {path} {states.shape} in {time.time() - t0:.1f}s")
  return 1 if failures else 0


if __name__ == "__main__":
  sys.exit(main())
