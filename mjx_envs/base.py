"""Environment API in the mujoco_playground / brax style: a `State` pytree and an abstract `MjxEnv`.

`reset(rng)` and `step(state, action)` are pure functions of their inputs, so they jit, vmap and
scan. Configs are frozen dataclasses: each env class exposes `default_config()`, and keyword
overrides are applied with `override_config`, which rejects unknown keys by name.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any, Mapping, TypeVar

from flax import struct
import jax
import mujoco
from mujoco import mjx

ConfigT = TypeVar("ConfigT")


@struct.dataclass
class State:
  """The state of one world (or, under `VmapWrapper`, of a batch with a leading [B] axis).

  Attributes:
    data: MJX physics data.
    obs: observation dict (name -> array), see the env's docstring.
    reward: [] float32.
    done: [] float32 (1.0 = episode over), brax's convention.
    metrics: dict of [] float32 values to log.
    info: dict of auxiliary arrays carried between steps (rng, controller state, step counter, ...).
  """

  data: mjx.Data
  obs: dict[str, jax.Array]
  reward: jax.Array
  done: jax.Array
  metrics: dict[str, jax.Array] = struct.field(default_factory=dict)
  info: dict[str, Any] = struct.field(default_factory=dict)


def override_config(config: ConfigT, overrides: Mapping[str, Any]) -> ConfigT:
  """Returns `dataclasses.replace(config, **overrides)`, rejecting unknown field names.

  Raises:
    TypeError: if `config` is not a dataclass instance.
    KeyError: naming every unknown key and listing the valid ones.
  """
  if not dataclasses.is_dataclass(config) or isinstance(config, type):
    raise TypeError(f"config must be a dataclass instance, got {type(config).__name__}")
  fields = {f.name for f in dataclasses.fields(config)}
  unknown = sorted(set(overrides) - fields)
  if unknown:
    raise KeyError(
      f"unknown {type(config).__name__} field(s) {unknown}; valid fields: {sorted(fields)}"
    )
  return dataclasses.replace(config, **overrides)


class MjxEnv(abc.ABC):
  """Abstract MJX environment with pure `reset` / `step`.

  Subclasses set `self._mj_model` / `self._mjx_model` and implement `default_config`, `reset`,
  `step` and `action_size`. Observation shapes are derived by tracing `reset`, never kept by hand.
  """

  def __init__(self, config: Any):
    self._config = config

  @classmethod
  @abc.abstractmethod
  def default_config(cls) -> Any:
    """The env's default frozen-dataclass config."""

  @abc.abstractmethod
  def reset(self, rng: jax.Array) -> State:
    """Pure reset from a PRNG key (`jax.random.PRNGKey` / `jax.random.key`)."""

  @abc.abstractmethod
  def step(self, state: State, action: jax.Array) -> State:
    """Pure step: one control step of `action` [action_size] from `state`."""

  @property
  @abc.abstractmethod
  def action_size(self) -> int:
    """Width of the action vector."""

  @property
  def config(self) -> Any:
    return self._config

  @property
  def observation_size(self) -> dict[str, tuple[int, ...]]:
    """Shape of every observation, from `jax.eval_shape` of `reset` (no computation runs)."""
    state = jax.eval_shape(self.reset, jax.random.PRNGKey(0))
    return jax.tree.map(lambda x: tuple(x.shape), state.obs)

  @property
  def mj_model(self) -> mujoco.MjModel:
    return self._mj_model

  @property
  def mjx_model(self) -> mjx.Model:
    return self._mjx_model

  @property
  def dt(self) -> float:
    """Control period [s]."""
    return self._config.ctrl_dt

  @property
  def unwrapped(self) -> "MjxEnv":
    return self
