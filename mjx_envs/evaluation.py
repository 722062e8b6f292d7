"""Batched closed-loop evaluation of a policy on LIBERO-style tasks (OpenVLA's protocol).

  result = evaluate_task(mjx_envs.load(name, render_cameras=()), policy, trials=50)
  suite = evaluate_suite("libero_spatial", lambda env: policy, trials=50)
  print(format_table([suite]))

Every trial of a task runs in one vmapped batch (chunks of `batch_size` worlds, the last padded
so each task compiles once): reset to initial state i (trial i uses row i mod N), 10 settle steps
`[0, 0, 0, 0, 0, 0, -1]` not checked for success, then the policy until its first success or the
task's `max_steps` (the env config's `episode_length`: Spatial 220, Object 280). See
`mjx_envs.rollout` for the loop. A policy factory receives the env (for its language, action size
or privileged layout) and returns a `rollout.Policy` or a stateless `fn(obs, key) -> action`.

Videos: for the first `video_worlds` trials a separate renderer draws agentview | wrist side by
side (upright, `video_size` square per camera) at every policy step, so evaluation of a
state-only env needs no camera observations for all worlds.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import tempfile
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_envs import registry
from mjx_envs.base import MjxEnv
from mjx_envs.robot import panda
from mjx_envs.rollout import NOOP_ACTION, NUM_NOOP_STEPS, PolicyPool, Rollout, shared_rollout

VIDEO_CAMERAS = ("agentview", panda.WRIST_CAMERA)  # drawn side by side in videos
CPU_MAX_BATCH = 128  # XLA-CPU: a vmapped MJX step at B=256 deadlocked (shared/specs/mjx.md 2)
ACCELERATOR_MAX_BATCH = 1024
CONTROL_HZ = 20


def configure_cpu_xla_flags() -> bool:
  """Adds `--xla_cpu_use_fusion_emitters=false` to XLA_FLAGS when it is safe and needed.

  MJX-JAX is pathologically slow on XLA-CPU's fusion emitters in jax 0.10 (shared/specs/mjx.md
  section 2); jax >= 0.11 no longer knows the flag and aborts on it, so it is only added for
  jax < 0.11 when the CPU is the backend (JAX_PLATFORMS names cpu, or no CUDA plugin is
  installed). Call before JAX initialises a backend (before the first computation).

  Returns:
    True when the flag is (now) in XLA_FLAGS.
  """
  flags = os.environ.get("XLA_FLAGS", "")
  if "xla_cpu_use_fusion_emitters" in flags:
    return True
  version = tuple(int(p) for p in jax.__version__.split(".")[:2] if p.isdigit())
  if version >= (0, 11):
    return False
  platforms = os.environ.get("JAX_PLATFORMS", "")
  plugins = ("jax_cuda12_plugin", "jax_cuda13_plugin", "jax_plugins.xla_cuda12",
             "jax_plugins.xla_cuda13")

  def installed(name: str) -> bool:
    try:
      return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:
      return False

  cpu = "cpu" in platforms if platforms else not any(installed(p) for p in plugins)
  if cpu:
    os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_use_fusion_emitters=false").strip()
  return cpu


def default_batch_size() -> int:
  """Worlds per rollout chunk: 128 on CPU, 1024 on accelerators."""
  return CPU_MAX_BATCH if jax.default_backend() == "cpu" else ACCELERATOR_MAX_BATCH


@dataclasses.dataclass(frozen=True)
class Video:
  """A recorded rollout: frames [T, H, 2 W, 3] uint8 (agentview | wrist), upright; [T, H, 3 W, 3]
  (agentview | wrist | the policy's panel) for a policy with `video_panel`."""

  init_index: int
  success: bool
  frames: np.ndarray


@dataclasses.dataclass(frozen=True)
class TaskResult:
  """Per-trial outcome of one task.

  Attributes:
    suite, task: names ("libero_spatial", LIBERO's task name).
    task_id: index in the suite's benchmark order (-1 if unknown).
    language: the instruction (LIBERO's `task.language`, when the env has one).
    init_indices: [N] int initial-state row of each trial.
    success: [N] bool.
    steps: [N] int policy steps taken (first success, else the steps run).
    max_steps: the step limit used.
    wall_time_s: seconds for the task, compile included.
    videos: recorded rollouts (not written to JSON).
  """

  suite: str
  task: str
  task_id: int
  language: str
  init_indices: np.ndarray
  success: np.ndarray
  steps: np.ndarray
  max_steps: int
  wall_time_s: float
  videos: tuple[Video, ...] = ()

  @property
  def num_trials(self) -> int:
    return int(self.success.size)

  @property
  def num_successes(self) -> int:
    return int(self.success.sum())

  @property
  def success_rate(self) -> float:
    return self.num_successes / max(self.num_trials, 1)

  @property
  def mean_steps_success(self) -> float | None:
    """Mean policy steps of the successful trials (None if there are none)."""
    return float(self.steps[self.success].mean()) if self.num_successes else None

  def to_json(self) -> dict[str, Any]:
    return {
      "task": self.task, "task_id": self.task_id, "language": self.language,
      "num_trials": self.num_trials, "num_successes": self.num_successes,
      "success_rate": self.success_rate, "mean_steps_success": self.mean_steps_success,
      "max_steps": self.max_steps, "wall_time_s": round(self.wall_time_s, 3),
      "init_indices": [int(i) for i in self.init_indices],
      "success": [bool(s) for s in self.success],
      "steps": [int(s) for s in self.steps],
    }


@dataclasses.dataclass(frozen=True)
class SuiteResult:
  """The task results of one suite; the suite rate is over all trials."""

  suite: str
  tasks: tuple[TaskResult, ...]

  @property
  def num_trials(self) -> int:
    return sum(t.num_trials for t in self.tasks)

  @property
  def num_successes(self) -> int:
    return sum(t.num_successes for t in self.tasks)

  @property
  def success_rate(self) -> float:
    return self.num_successes / max(self.num_trials, 1)

  def to_json(self) -> dict[str, Any]:
    return {"suite": self.suite, "num_trials": self.num_trials,
            "num_successes": self.num_successes, "success_rate": self.success_rate,
            "tasks": [t.to_json() for t in self.tasks]}


def _video_recorder(env: MjxEnv, worlds: int, size: int):
  from mjx_envs import render  # pylint: disable=import-outside-toplevel

  renderer = render.Renderer(env.mj_model, VIDEO_CAMERAS, size, size)

  def frames(data) -> jax.Array:  # batched data -> [V, H, 2 W, 3] uint8
    data = jax.tree.map(lambda x: x[:worlds], data)
    rgb = jax.vmap(renderer.render_data)(data)["rgb"]  # [V, 2, H, W, 3]
    return jnp.concatenate([rgb[:, 0], rgb[:, 1]], axis=2)

  return frames


def _panel_frames(panel: np.ndarray, num_frames: int, size: int) -> np.ndarray:
  """[K, h, w, 3] keyframes -> [num_frames, size, size, 3]: frame t shows keyframe t K // T
  (nearest-neighbour resized; mjx_envs has no image library)."""
  k, h, w = panel.shape[:3]
  pick = np.minimum(np.arange(num_frames) * k // max(num_frames, 1), k - 1)
  rows = np.arange(size) * h // size
  cols = np.arange(size) * w // size
  return panel[pick][:, rows][:, :, cols]


def evaluate_task(
  env: MjxEnv,
  policy: Any,
  *,
  trials: int | None = None,
  max_steps: int | None = None,
  num_noop: int = NUM_NOOP_STEPS,
  seed: int = 7,
  batch_size: int | None = None,
  video_worlds: int = 0,
  video_size: int = 128,
  task_id: int = -1,
  cache: dict | None = None,
) -> TaskResult:
  """Runs `trials` episodes of one task in batches and collects per-trial results.

  Args:
    env: an unbatched task env with `init_states` [N, S] and `reset_to_state` (`LiberoTaskEnv`).
    policy: a `rollout.Policy` or `fn(obs, key) -> action` on [B]-batched observations.
    trials: episodes; trial i starts from row i mod N (default N, OpenVLA's 50).
    max_steps: policy steps per episode (default the env config's `episode_length`).
    num_noop: settle steps before the policy.
    seed: PRNG seed (chunk c of task t uses `fold_in(fold_in(PRNGKey(seed), t), c)`).
    batch_size: worlds per compiled batch (default `min(trials, default_batch_size())`).
    video_worlds: record agentview | wrist frames of the first this-many trials. A policy with
      `video_panel(carry) -> [B, K, h, w, 3] uint8` (e.g. the keyframes it imagined) gets a
      third panel: at video frame t of T, its frame floor(t K / T), so K keyframes of the whole
      task play alongside the real episode.
    video_size: square side of each camera in the videos.
    task_id: stored in the result.
    cache: a dict shared across calls: tasks with the same `rollout.structure_key` and the same
      policy object reuse one compiled rollout (`rollout.shared_rollout`).

  Returns:
    A `TaskResult`.

  Raises:
    ValueError: non-positive trials or batch size, or an env without initial states.
  """
  start = time.perf_counter()
  states = np.asarray(getattr(env, "init_states", np.zeros((0, 0))))
  if states.ndim != 2 or states.shape[0] == 0:
    raise ValueError(f"{type(env).__name__} has no init_states [N, state_size] to evaluate from")
  n_rows = states.shape[0]
  trials = n_rows if trials is None else int(trials)
  max_steps = int(max_steps or env.config.episode_length)
  batch_size = min(trials, int(batch_size or default_batch_size()))
  if trials < 1 or batch_size < 1:
    raise ValueError(f"trials and batch_size must be >= 1, got {trials}, {batch_size}")
  video_worlds = min(int(video_worlds), batch_size)

  def build():
    draw = None
    if video_worlds > 0:
      draw = jax.jit(_video_recorder(env, video_worlds, video_size))
    record = None if draw is None else (lambda state, action: draw(state.data))
    return Rollout(env, policy, max_steps=max_steps, num_noop=num_noop, record=record), draw

  settings = (max_steps, num_noop, video_worlds, video_size)
  rollout, draw = shared_rollout(cache, env, policy, settings, build)

  index = np.arange(trials) % n_rows
  key = jax.random.fold_in(jax.random.PRNGKey(seed), max(task_id, 0))
  success, steps, videos = [], [], []
  for c, lo in enumerate(range(0, trials, batch_size)):
    chunk = index[lo:lo + batch_size]
    padded = np.resize(chunk, batch_size)  # repeat rows to a fixed batch: one compile per task
    out = rollout(jnp.asarray(states[padded]), jnp.asarray(padded, jnp.int32),
                  jax.random.fold_in(key, c))
    success.append(np.asarray(out.success)[:chunk.size])
    steps.append(np.asarray(out.steps)[:chunk.size])
    if c == 0 and video_worlds > 0:
      frames = np.asarray(out.records)  # [T, V, H, 2W, 3]
      last = np.asarray(draw(out.final_state.data))  # the state ending each episode
      panel = None
      if callable(getattr(policy, "video_panel", None)):
        panel = policy.video_panel(out.final_carry)
        panel = None if panel is None else np.asarray(panel)
      for v in range(min(video_worlds, chunk.size)):
        n = int(steps[0][v])
        clip = np.concatenate([frames[:n, v], last[v:v + 1]], axis=0)
        if panel is not None:
          clip = np.concatenate([clip, _panel_frames(panel[v], len(clip), video_size)], axis=2)
        videos.append(Video(int(chunk[v]), bool(success[0][v]), clip))
  base = env.unwrapped
  suite, task = str(getattr(base, "suite", "")), str(getattr(base, "task", type(base).__name__))
  return TaskResult(
    suite=suite, task=task, task_id=task_id, language=str(getattr(env, "language", "")),
    init_indices=index, success=np.concatenate(success), steps=np.concatenate(steps),
    max_steps=max_steps, wall_time_s=time.perf_counter() - start, videos=tuple(videos),
  )


def evaluate_suite(
  suite: str,
  make_policy: Callable[[MjxEnv], Any],
  *,
  tasks: Sequence[int] | None = None,
  env_overrides: dict[str, Any] | None = None,
  on_task: Callable[[TaskResult], None] | None = None,
  **kwargs: Any,
) -> SuiteResult:
  """`evaluate_task` on every (or the selected) task of a registered suite, in benchmark order.

  Args:
    suite: a registered suite (`mjx_envs.list_suites()`).
    make_policy: `make_policy(env) -> policy`, called once per task, or once per env structure
      when it is marked `task_agnostic` (`rollout.policy_factory`); then tasks that share a
      compiled model and goal (all of LIBERO-Spatial) also share one compiled rollout.
    tasks: task indices in the suite's order (default all).
    env_overrides: config overrides for `mjx_envs.load` (default `render_cameras=()`).
    on_task: called with each `TaskResult` as soon as it is done (progress printing).
    **kwargs: passed to `evaluate_task` (trials, max_steps, seed, batch_size, video_worlds, ...).

  Raises:
    KeyError: unknown suite. IndexError: a task index outside the suite.
  """
  names = registry.list_tasks(suite)
  chosen = range(len(names)) if tasks is None else list(tasks)
  for i in chosen:
    if not 0 <= i < len(names):
      raise IndexError(f"task index {i} is outside {suite}'s tasks 0..{len(names) - 1}")
  overrides = {"render_cameras": ()} if env_overrides is None else dict(env_overrides)
  policies, cache, results = PolicyPool(make_policy), {}, []
  for i in chosen:
    env = registry.load(names[i], **overrides)
    result = evaluate_task(env, policies(env), task_id=i, cache=cache, **kwargs)
    if on_task is not None:
      on_task(result)
    results.append(result)
  return SuiteResult(suite, tuple(results))


# ---- reporting ----------------------------------------------------------------------------------


def format_table(results: Sequence[SuiteResult], name_width: int = 60) -> str:
  """A plain-text table: one row per task, a row per suite, and an overall row."""
  header = f"{'suite':<16} {'id':>3}  {'task':<{name_width}} {'success':>13} {'steps':>7}"
  lines = [header, "-" * len(header)]

  def row(suite, tid, name, k, n, steps):
    name = name if len(name) <= name_width else name[: name_width - 3] + "..."
    rate = f"{k:>3}/{n:<3} {100.0 * k / max(n, 1):5.1f}%"
    steps = "" if steps is None else f"{steps:7.1f}"
    return f"{suite:<16} {tid:>3}  {name:<{name_width}} {rate:>13} {steps:>7}"

  for s in results:
    for t in s.tasks:
      lines.append(row(s.suite, str(t.task_id), t.language or t.task, t.num_successes,
                       t.num_trials, t.mean_steps_success))
    lines.append(row(s.suite, "", "(suite)", s.num_successes, s.num_trials, None))
  if len(results) > 1:
    k, n = sum(s.num_successes for s in results), sum(s.num_trials for s in results)
    lines.append(row("all", "", "(all suites)", k, n, None))
  return "\n".join(lines)


def results_to_json(
  results: Sequence[SuiteResult], num_noop: int = NUM_NOOP_STEPS, **meta: Any
) -> dict[str, Any]:
  """JSON-ready dict: `meta` (policy, seed, device, ...), the protocol, each suite, overall."""
  k, n = sum(s.num_successes for s in results), sum(s.num_trials for s in results)
  return {
    **meta,
    "protocol": {"num_noop": num_noop, "noop_action": list(NOOP_ACTION),
                 "success": "latched at the first successful policy step"},
    "suites": {s.suite: s.to_json() for s in results},
    "overall": {"num_trials": n, "num_successes": k, "success_rate": k / max(n, 1)},
  }


def _atomic_path(path: str, suffix: str) -> tuple[str, str]:
  directory = os.path.dirname(os.path.abspath(path))
  os.makedirs(directory, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{os.path.basename(path)}.", suffix=suffix)
  os.close(fd)
  return directory, tmp


def write_json(path: str, obj: Any) -> None:
  """Writes `obj` as JSON atomically (temporary sibling + os.replace)."""
  _, tmp = _atomic_path(path, ".tmp")
  try:
    with open(tmp, "w") as f:
      json.dump(obj, f, indent=2)
      f.write("\n")
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise


def write_video(path: str, frames: np.ndarray, fps: int = CONTROL_HZ) -> None:
  """Writes [T, H, W, 3] uint8 RGB frames as an mp4 (OpenCV, mp4v) atomically.

  Raises:
    ValueError: frames of the wrong shape or dtype. RuntimeError: OpenCV cannot write mp4.
  """
  import cv2  # pylint: disable=import-outside-toplevel

  frames = np.asarray(frames)
  if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or not len(frames):
    raise ValueError(f"{path}: frames must be [T>0, H, W, 3] uint8, got {frames.shape} "
                     f"{frames.dtype}")
  _, tmp = _atomic_path(path, ".tmp.mp4")  # OpenCV picks the container from the extension
  try:
    h, w = frames.shape[1:3]
    writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
      raise RuntimeError(f"{path}: OpenCV could not open an mp4v writer")
    for frame in frames:
      writer.write(frame[..., ::-1])  # RGB -> BGR
    writer.release()
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise


__all__ = [
  "SuiteResult",
  "TaskResult",
  "Video",
  "configure_cpu_xla_flags",
  "default_batch_size",
  "evaluate_suite",
  "evaluate_task",
  "format_table",
  "results_to_json",
  "write_json",
  "write_video",
]
