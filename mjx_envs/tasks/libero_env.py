"""`LiberoTaskEnv`: one LIBERO-Spatial / -Object task on `ManipulationEnv`.

  env = mjx_envs.load(mjx_envs.list_tasks("libero_spatial")[8])  # ..._next_to_the_plate_...
  state = jax.jit(env.reset)(key)                 # a random one of the 50 fixed initial states
  state = jax.jit(env.reset_to_index)(7, key)     # initial state 7
  env.language        # LIBERO's task.language (from the file name; what VLA data uses)
  env.bddl_language   # the BDDL (:language ...) string

Success (`reward` = `done`) is the conjunction of the BDDL goal predicates
(`mjx_envs.tasks.predicates`). Initial states come from the shipped `.npy` files
(`mjx_envs.tasks.init_states`); a row also sets the fixtures' (mocap) poses.

Privileged observations for scripted experts (float32):
  privileged/<object>_pos    [3]  body origin of every object, BDDL order
  privileged/<object>_quat   [4]  its orientation, xyzw (robosuite's convention)
  privileged/goal_object_pos [3], privileged/goal_object_quat [4]: the goal's first argument
  privileged/goal_target_pos [3]  the goal's second argument: an object origin or a site centre
  privileged/goal_target_size [3] the site's half-size (zeros when the target is an object)
  privileged/goal<i>_target_pos [3], privileged/goal<i>_target_size [3]: the same for goal
                                  predicate i of every two-argument goal (On/In), i from 0, in
                                  tasks whose goal has several predicates (`goal_target_key`)
  privileged/<fixture>_qpos  [k]  articulation joints of fixtures that have them
  privileged/<fixture>_pos   [3], privileged/<fixture>_quat [4] (xyzw): pose of every mocap
                                  fixture (cabinet, stove), so experts can avoid its parts
`info["init_index"]` (int32) is the row the episode started from (-1 after a plain `reset_to`).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from mujoco import mjx
import numpy as np

from mjx_envs import base
from mjx_envs.bddl import language_from_filename
from mjx_envs.manipulation import ManipulationConfig, ManipulationEnv
from mjx_envs.tasks import init_states, suites
from mjx_envs.tasks.predicates import GoalChecker


def default_config(suite: str) -> ManipulationConfig:
  """`ManipulationConfig` with the suite's episode length (220 Spatial, 280 Object)."""
  return ManipulationConfig(episode_length=suites.get_suite(suite).max_episode_steps)


def goal_target_key(num_goals: int, index: int) -> str:
  """The observation key stem (`privileged/<stem>_pos` / `_size`) of goal predicate `index`'s
  place target: `goal_target` in single-predicate tasks, else `goal<index>_target`.

  Single-predicate tasks keep exactly their old observation set: an extra output changes the
  compiled step, and MJX's float32 contacts then round differently, which moved the LIBERO-Object
  expert's episodes (orange juice, states 0-3: 4/4 -> 2/4) although no value changed.
  """
  return "goal_target" if num_goals == 1 else f"goal{index}_target"


class LiberoTaskEnv(ManipulationEnv):
  """A LIBERO task: scene from its BDDL file, goal predicates as success, fixed initial states.

  Args:
    suite: e.g. "libero_spatial".
    task: the task name (LIBERO's BDDL file name without `.bddl`).
    config: a `ManipulationConfig` (default: `default_config(suite)`).
    **overrides: config fields to replace.

  Raises:
    KeyError: unknown suite or task (the message lists the valid ones).
    InitStateError: missing or malformed initial-state file.
  """

  def __init__(self, suite: str, task: str, config: Any = None, **overrides: Any):
    self._problem = suites.problem(suite, task)
    self._scene = suites.scene(suite, task)
    self.suite, self.task = suite, task
    super().__init__(self._scene.mj_model, config or default_config(suite), **overrides)
    scene = self._scene
    self._goal = GoalChecker(scene, self._problem.goal, self._problem.source)
    self._states = init_states.load(init_states.path_for(suite, task), scene.state_size)
    self._nq = scene.mj_model.nq
    self._mocap_ids = np.array([scene.entities[f].mocap_id for f in scene.fixture_names], np.int32)
    self._obj_bodies = {o: scene.entities[o].body_id for o in scene.object_names}
    self._fixture_bodies = {f: scene.entities[f].body_id for f in scene.fixture_names}
    goal = self._problem.goal[0]
    if goal.args[0] in scene.entities:
      self._goal_obj = scene.entities[goal.args[0]].body_id
    else:  # `Open <drawer region>` (LIBERO-Goal): the body that carries the site, the drawer
      self._goal_obj = int(scene.mj_model.site_bodyid[scene.sites[goal.args[0]].site_id])
    target = goal.args[1] if len(goal.args) > 1 else goal.args[0]
    self._goal_target = self._target_of(target)
    # Per-predicate place targets (multi-stage experts): goal i of (On|In <object> <target>).
    goal = self._problem.goal
    self._goal_targets = {i: self._target_of(p.args[1]) for i, p in enumerate(goal)
                          if len(p.args) == 2 and goal_target_key(len(goal), i) != "goal_target"}
    self._fixture_joints = {f: np.array(scene.entities[f].joint_qpos_adr, np.int32)
                            for f in scene.fixture_names if scene.entities[f].joint_qpos_adr}

  def _target_of(self, name: str):
    """("body" | "site", model id, half-size [3]) of a goal argument: an object or a site."""
    scene = self._scene
    if name in scene.entities:
      return ("body", scene.entities[name].body_id, np.zeros(3, np.float32))
    site = scene.sites[name]
    return ("site", site.site_id, np.asarray(site.size, np.float32))

  @classmethod
  def default_config(cls) -> ManipulationConfig:
    return ManipulationConfig()

  # ---- task facts --------------------------------------------------------------------------

  @property
  def language(self) -> str:
    """LIBERO's `task.language` (file name, underscores -> spaces)."""
    return language_from_filename(self.task)

  @property
  def bddl_language(self) -> str:
    """The BDDL `(:language ...)` instruction (LIBERO's `env.language_instruction`)."""
    return self._problem.language

  @property
  def problem(self):
    return self._problem

  @property
  def scene(self):
    return self._scene

  @property
  def object_names(self) -> tuple[str, ...]:
    return self._scene.object_names

  @property
  def init_states(self) -> np.ndarray:
    """[N, nq + 7 * n_fixtures] float64 rows (see `mjx_envs.tasks.init_states`)."""
    return self._states

  @property
  def num_init_states(self) -> int:
    return int(self._states.shape[0])

  # ---- hooks ---------------------------------------------------------------------------------

  def _initial_qpos(self, rng: jax.Array) -> jax.Array:
    idx = jax.random.randint(rng, (), 0, self.num_init_states)
    return jnp.asarray(self._states[:, : self._nq], jnp.float32)[idx]

  def _success(self, data: mjx.Data) -> jax.Array:
    return self._goal(data)

  def _extra_obs(self, data: mjx.Data) -> dict[str, jax.Array]:
    obs = {}
    xyzw = lambda q: jnp.concatenate([q[1:], q[:1]])
    for name, b in self._obj_bodies.items():
      obs[f"privileged/{name}_pos"] = data.xpos[b]
      obs[f"privileged/{name}_quat"] = xyzw(data.xquat[b])
    obs["privileged/goal_object_pos"] = data.xpos[self._goal_obj]
    obs["privileged/goal_object_quat"] = xyzw(data.xquat[self._goal_obj])
    targets = {"goal_target": self._goal_target}
    targets.update({f"goal{i}_target": t for i, t in self._goal_targets.items()})
    for key, (kind, idx, size) in targets.items():
      obs[f"privileged/{key}_pos"] = data.xpos[idx] if kind == "body" else data.site_xpos[idx]
      obs[f"privileged/{key}_size"] = jnp.asarray(size)
    for name, adr in self._fixture_joints.items():
      obs[f"privileged/{name}_qpos"] = data.qpos[adr]
    for name, b in self._fixture_bodies.items():
      obs[f"privileged/{name}_pos"] = data.xpos[b]
      obs[f"privileged/{name}_quat"] = xyzw(data.xquat[b])
    return obs

  # ---- resets --------------------------------------------------------------------------------

  def reset(self, rng: jax.Array) -> base.State:
    """Starts from a uniformly drawn fixed initial state."""
    rng, key = jax.random.split(rng)
    return self.reset_to_index(jax.random.randint(key, (), 0, self.num_init_states), rng)

  def reset_to_index(self, index, rng: jax.Array) -> base.State:
    """Starts from fixed initial state `index` (an int or a traced int32 scalar)."""
    row = jnp.asarray(self._states, jnp.float32)[index]
    state = self.reset_to_state(row, rng)
    return state.replace(info={**state.info, "init_index": jnp.asarray(index, jnp.int32)})

  def reset_to_state(self, row: jax.Array, rng: jax.Array) -> base.State:
    """Starts from a full init-state row: qpos, then each fixture's pose (pos, quat wxyz)."""
    row = jnp.asarray(row, jnp.float32)
    if row.shape != (self._scene.state_size,):
      raise ValueError(f"reset_to_state: row has shape {row.shape}, expected "
                       f"({self._scene.state_size},) = nq + 7 * n_fixtures")
    mocap = {}
    if self._mocap_ids.size:
      poses = row[self._nq:].reshape(-1, 7)
      nominal = self._mjx_nominal_mocap()
      mocap = {"mocap_pos": nominal[0].at[self._mocap_ids].set(poses[:, :3]),
               "mocap_quat": nominal[1].at[self._mocap_ids].set(poses[:, 3:])}
    state = super().reset_to(row[: self._nq], rng, **mocap)
    return state.replace(info={**state.info, "init_index": jnp.asarray(-1, jnp.int32)})

  def _mjx_nominal_mocap(self):
    m = self._mj_model
    bodies = np.flatnonzero(m.body_mocapid >= 0)
    order = np.argsort(m.body_mocapid[bodies])
    return (jnp.asarray(m.body_pos[bodies][order], jnp.float32),
            jnp.asarray(m.body_quat[bodies][order], jnp.float32))

  def reset_to(self, qpos: jax.Array, rng: jax.Array, **mocap: jax.Array) -> base.State:
    """`ManipulationEnv.reset_to`; without `mocap_pos`/`mocap_quat` the fixtures stay at their
    nominal (region-centre) poses."""
    state = super().reset_to(qpos, rng, **mocap)
    return state.replace(info={**state.info, "init_index": jnp.asarray(-1, jnp.int32)})


def make_factory(suite: str, task: str):
  """A registry factory: `factory(**overrides) -> LiberoTaskEnv`."""

  def factory(**overrides: Any) -> LiberoTaskEnv:
    return LiberoTaskEnv(suite, task, **overrides)

  factory.default_config = lambda: default_config(suite)
  return factory


__all__ = ["LiberoTaskEnv", "default_config", "make_factory"]
