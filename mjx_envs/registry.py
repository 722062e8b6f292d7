"""Registry of environments by "suite/TaskName".

Task modules register a factory per task with `register_environment`; `load(name, **overrides)`
builds the env with config overrides. The built-in suites live in `mjx_envs.tasks`, which is
imported on the first lookup (not at `import mjx_envs`, so importing the package stays cheap and
free of import cycles). Its `__init__` must register every task it ships.
"""

from __future__ import annotations

import difflib
import importlib
import importlib.util
from typing import Any, Callable

from mjx_envs.base import MjxEnv

EnvFactory = Callable[..., MjxEnv]

_REGISTRY: dict[str, EnvFactory] = {}
_DEFAULT_CONFIGS: dict[str, Callable[[], Any]] = {}
_BUILTIN_PACKAGES = ("mjx_envs.tasks",)
_builtins_loaded = False


def _split(name: str) -> tuple[str, str]:
  parts = name.split("/")
  if len(parts) != 2 or not all(parts):
    raise ValueError(f"environment names look like 'suite/TaskName', got {name!r}")
  return parts[0], parts[1]


def _load_builtins() -> None:
  global _builtins_loaded
  if _builtins_loaded:
    return
  _builtins_loaded = True  # set first: the task modules call register_environment while importing
  try:
    for package in _BUILTIN_PACKAGES:
      # A missing package is fine (not written yet); an error inside one must surface, not hide.
      if importlib.util.find_spec(package) is not None:
        importlib.import_module(package)
  except BaseException:
    _builtins_loaded = False
    raise


def register_environment(
  name: str,
  factory: EnvFactory,
  *,
  default_config: Callable[[], Any] | None = None,
  overwrite: bool = False,
) -> None:
  """Registers `factory(**overrides) -> MjxEnv` under `name`.

  Args:
    name: "suite/TaskName" (exactly one "/", both parts non-empty).
    factory: builds the env; receives `load`'s keyword overrides.
    default_config: returns the task's default config, for `get_default_config`. Defaults to the
      factory's (or its `functools.partial` target's) `default_config` attribute, if any.
    overwrite: replace an existing registration instead of raising.

  Raises:
    ValueError: malformed name, or a name already registered (without `overwrite`).
  """
  _split(name)
  if name in _REGISTRY and not overwrite:
    raise ValueError(f"environment {name!r} is already registered")
  _REGISTRY[name] = factory
  if default_config is None:
    target = getattr(factory, "func", factory)
    default_config = getattr(target, "default_config", None)
  if default_config is not None:
    _DEFAULT_CONFIGS[name] = default_config
  else:
    _DEFAULT_CONFIGS.pop(name, None)


def _unknown(name: str) -> KeyError:
  names = list(_REGISTRY)
  close = difflib.get_close_matches(name, names, n=5, cutoff=0.5)
  # Also match the task part alone, so a right task under a wrong suite is still suggested.
  by_task = {n.split("/")[1]: n for n in names}
  task = name.rsplit("/", 1)[-1]
  close += [by_task[t] for t in difflib.get_close_matches(task, list(by_task), n=5)]
  close = list(dict.fromkeys(close))
  hint = f" Did you mean: {', '.join(close)}?" if close else ""
  suites = ", ".join(list_suites()) or "none"
  return KeyError(f"unknown environment {name!r}.{hint} Registered suites: {suites}.")


def load(name: str, **overrides: Any) -> MjxEnv:
  """Builds the environment registered as `name`.

  Args:
    name: "suite/TaskName", e.g. "libero_spatial/<task>" (see `list_tasks`).
    **overrides: config fields to change, passed to the factory.

  Returns:
    The env.

  Raises:
    KeyError: unknown name; the message lists close matches and the registered suites.
  """
  _load_builtins()
  if name not in _REGISTRY:
    raise _unknown(name)
  return _REGISTRY[name](**overrides)


def get_default_config(name: str) -> Any:
  """The default config of a registered task.

  Raises:
    KeyError: unknown name, or a factory registered without a default config.
  """
  _load_builtins()
  if name not in _REGISTRY:
    raise _unknown(name)
  if name not in _DEFAULT_CONFIGS:
    raise KeyError(f"environment {name!r} was registered without a default_config")
  return _DEFAULT_CONFIGS[name]()


def list_suites() -> list[str]:
  """Registered suite names, in registration order."""
  _load_builtins()
  return list(dict.fromkeys(n.split("/")[0] for n in _REGISTRY))


def list_tasks(suite: str) -> list[str]:
  """Full names ("suite/TaskName", ready for `load`) of a suite's tasks, in registration order.

  Raises:
    KeyError: unknown suite; the message lists the registered suites.
  """
  _load_builtins()
  tasks = [n for n in _REGISTRY if n.split("/")[0] == suite]
  if not tasks:
    suites = list_suites()
    close = difflib.get_close_matches(suite, suites, n=3)
    hint = f" Did you mean: {', '.join(close)}?" if close else ""
    raise KeyError(
      f"unknown suite {suite!r}.{hint} Registered suites: {', '.join(suites) or 'none'}."
    )
  return tasks


def unregister_environment(name: str) -> None:
  """Removes a registration (tests use this to clean up). Unknown names are ignored."""
  _REGISTRY.pop(name, None)
  _DEFAULT_CONFIGS.pop(name, None)
