"""Registry: registration, load with overrides, listing, and errors that name the problem."""

import dataclasses
import functools

import jax.numpy as jnp
import pytest

import mjx_envs
from mjx_envs import base, registry


@dataclasses.dataclass(frozen=True)
class TinyConfig:
  ctrl_dt: float = 0.05
  episode_length: int = 220


class TinyEnv(base.MjxEnv):
  """Smallest concrete env: enough to be built, configured and identified."""

  def __init__(self, task: str = "a", **overrides):
    super().__init__(base.override_config(TinyConfig(), overrides))
    self.task = task

  @classmethod
  def default_config(cls):
    return TinyConfig()

  @property
  def action_size(self):
    return 7

  def reset(self, rng):
    zero = jnp.zeros(())
    return base.State(data={}, obs={"x": jnp.zeros(3)}, reward=zero, done=zero)

  def step(self, state, action):
    return state


@pytest.fixture(autouse=True)
def isolated_registry(monkeypatch):
  """An empty registry that does not import mjx_envs.tasks (another helper owns that package)."""
  monkeypatch.setattr(registry, "_REGISTRY", {})
  monkeypatch.setattr(registry, "_DEFAULT_CONFIGS", {})
  monkeypatch.setattr(registry, "_builtins_loaded", True)


def _register_suites():
  for suite, tasks in (("libero_spatial", ("PickBowlNextToPlate", "PickBowlOnStove")),
                       ("libero_object", ("PickKetchup",))):
    for task in tasks:
      mjx_envs.register_environment(f"{suite}/{task}", functools.partial(TinyEnv, task))


def test_load_list_and_overrides():
  _register_suites()
  assert mjx_envs.list_suites() == ["libero_spatial", "libero_object"]
  assert mjx_envs.list_tasks("libero_spatial") == [
    "libero_spatial/PickBowlNextToPlate", "libero_spatial/PickBowlOnStove",
  ]
  env = mjx_envs.load("libero_object/PickKetchup", episode_length=280)
  assert isinstance(env, TinyEnv) and env.task == "PickKetchup"
  assert env.config.episode_length == 280
  # The default config comes from the partial's target class.
  assert mjx_envs.get_default_config("libero_object/PickKetchup") == TinyConfig()
  with pytest.raises(KeyError, match="episode_lenght"):
    mjx_envs.load("libero_object/PickKetchup", episode_lenght=3)


def test_unknown_name_lists_close_matches_and_suites():
  _register_suites()
  with pytest.raises(KeyError) as err:
    mjx_envs.load("libero_spatial/PickBowlNextToPlates")
  msg = str(err.value)
  assert "libero_spatial/PickBowlNextToPlate" in msg and "Did you mean" in msg
  assert "libero_object" in msg and "libero_spatial" in msg
  # Right task under the wrong suite: still suggested.
  with pytest.raises(KeyError, match="libero_object/PickKetchup"):
    mjx_envs.load("libero_goal/PickKetchup")
  with pytest.raises(KeyError, match="Registered suites: libero_spatial, libero_object"):
    mjx_envs.load("nothing/Like_this_at_all_xyz")
  with pytest.raises(KeyError, match="unknown suite 'libero_spatail'.*libero_spatial"):
    mjx_envs.list_tasks("libero_spatail")
  with pytest.raises(KeyError, match="unknown environment"):
    mjx_envs.get_default_config("libero_goal/Nope")


def test_registration_errors():
  mjx_envs.register_environment("suite/Task", TinyEnv)
  with pytest.raises(ValueError, match="already registered"):
    mjx_envs.register_environment("suite/Task", TinyEnv)
  mjx_envs.register_environment("suite/Task", functools.partial(TinyEnv, "b"), overwrite=True)
  assert mjx_envs.load("suite/Task").task == "b"
  for bad in ("NoSuite", "a/b/c", "/Task", "suite/"):
    with pytest.raises(ValueError, match="suite/TaskName"):
      mjx_envs.register_environment(bad, TinyEnv)
  mjx_envs.register_environment("suite/Plain", lambda **kw: TinyEnv(**kw))
  with pytest.raises(KeyError, match="without a default_config"):
    mjx_envs.get_default_config("suite/Plain")
  mjx_envs.unregister_environment("suite/Plain")
  assert mjx_envs.list_tasks("suite") == ["suite/Task"]


def test_builtin_tasks_are_imported_on_first_lookup(monkeypatch):
  imported = []
  monkeypatch.setattr(registry, "_builtins_loaded", False)
  monkeypatch.setattr(registry, "_BUILTIN_PACKAGES", ("json",))  # stands in for mjx_envs.tasks
  monkeypatch.setattr(registry.importlib, "import_module", lambda name: imported.append(name))
  assert mjx_envs.list_suites() == []
  mjx_envs.list_suites()
  assert imported == ["json"]  # once, on first use


def test_a_failing_builtin_import_surfaces_and_is_retried(monkeypatch):
  monkeypatch.setattr(registry, "_builtins_loaded", False)
  monkeypatch.setattr(registry, "_BUILTIN_PACKAGES", ("json",))

  def boom(name):
    raise RuntimeError(f"broken task package {name}")

  monkeypatch.setattr(registry.importlib, "import_module", boom)
  for _ in range(2):
    with pytest.raises(RuntimeError, match="broken task package json"):
      mjx_envs.list_suites()
