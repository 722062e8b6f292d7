"""LIBERO-Spatial and LIBERO-Object as registered `mjx_envs` tasks.

Importing this package registers `libero_spatial/<task>` and `libero_object/<task>` for every task
in `suites.SUITES`, in LIBERO's benchmark order (so `mjx_envs.list_tasks(suite)` returns that
order). Building an env compiles its scene on first use; all ten Spatial tasks share one model.

Layout:
  bddl_files/<suite>/<task>.bddl   task definitions in LIBERO's BDDL syntax (written for us)
  init_files/<suite>/<task>.npy    50 fixed initial states per task (`init_states`)
  scene.py        BDDL problem -> compiled MjModel (arena, Panda, objects, fixtures, region sites)
  predicates.py   On / In / Open / Close / Turnon / Turnoff in JAX
  init_states.py  deterministic sampling + settling of initial states, file IO
  libero_env.py   LiberoTaskEnv(ManipulationEnv)
  make_init_states.py  `python -m mjx_envs.tasks.make_init_states` regenerates init_files/
"""

from mjx_envs.registry import register_environment
from mjx_envs.tasks.libero_env import LiberoTaskEnv, default_config, make_factory
from mjx_envs.tasks.suites import SUITES, Suite, get_suite

for _suite in SUITES.values():
  for _task in _suite.tasks:
    register_environment(f"{_suite.name}/{_task}", make_factory(_suite.name, _task),
                         overwrite=True)

__all__ = ["LiberoTaskEnv", "SUITES", "Suite", "default_config", "get_suite"]
