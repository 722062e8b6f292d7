"""LIBERO-style robot manipulation suites as vectorized MuJoCo MJX environments.

Depends only on jax, numpy, mujoco, mujoco-mjx, brax and flax.struct; never on d4m_jax.

    import mjx_envs
    mjx_envs.list_suites()                    # e.g. ["libero_object", "libero_spatial"]
    names = mjx_envs.list_tasks("libero_spatial")
    env = mjx_envs.load(names[0], image_size=256)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    state = jax.jit(env.step)(state, jnp.zeros(env.action_size))
"""

from mjx_envs.base import MjxEnv, State, override_config
from mjx_envs.registry import (
  get_default_config,
  list_suites,
  list_tasks,
  load,
  register_environment,
  unregister_environment,
)

__all__ = [
  "MjxEnv",
  "State",
  "get_default_config",
  "list_suites",
  "list_tasks",
  "load",
  "override_config",
  "register_environment",
  "unregister_environment",
]
