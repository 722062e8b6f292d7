"""Batched demonstration collection: roll a policy out, keep the successes, append them to HDF5.

  summary = collect_task(env, expert, num_episodes=50, out_dir="data/mjx_libero",
                         policy_name="expert", task_id=0)

Attempts are numbered per task: attempt a starts from initial state `a mod N`. Attempts run in
chunks of `batch_size` consecutive ones, and a chunk's PRNG key is `fold_in(PRNGKey(seed), its
first attempt)` (a deterministic policy without action noise makes each attempt a function of
its initial state alone; a stochastic one also depends on where the chunk started). Each chunk
runs LIBERO's protocol (`mjx_envs.rollout`: 10 settle steps, then the policy until success or
`max_steps`), and its kept episodes are appended to the task file atomically together with the
attempt counter, so a re-run continues after the last attempt tried and never repeats one.
Recorded steps start after the settle steps (as OpenVLA's regenerated data, which drops no-ops);
`states[0]` is therefore the settled state, and the shipped init row is kept in the demo attrs.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_envs.base import MjxEnv, State
from mjx_envs.data import libero_hdf5 as fmt
from mjx_envs.rollout import NUM_NOOP_STEPS, Rollout, as_policy, shared_rollout

# env observation -> dataset obs name (LIBERO's HDF5 keys).
IMAGE_OBS = {"agentview_image": "agentview_rgb", "wrist_image": "eye_in_hand_rgb"}


@dataclasses.dataclass(frozen=True)
class TaskSummary:
  """Outcome of collecting one task (this run, and what the file now holds)."""

  suite: str
  task: str
  path: str
  episodes: int  # demos in the file
  new_episodes: int  # added by this run
  attempts: int  # attempts made by this run
  successes: int  # successful attempts of this run
  frames: int  # samples in the file (sum of num_samples)
  bytes: int  # file size

  @property
  def success_rate(self) -> float:
    return self.successes / max(self.attempts, 1)


def record_step(state: State, action: jax.Array) -> dict[str, jax.Array]:
  """What `Rollout` stores per policy step (batched pre-step state and the action)."""
  obs, d = state.obs, state.data
  rec = {IMAGE_OBS[k]: obs[k] for k in IMAGE_OBS if k in obs}
  rec.update(joint_pos=obs["joint_pos"], eef_pos=obs["eef_pos"], eef_quat=obs["eef_quat"],
             gripper_qpos=obs["gripper_qpos"], time=d.time, qpos=d.qpos, qvel=d.qvel,
             gripper_accum=state.info["gripper_accum"], action=jnp.clip(action, -1.0, 1.0))
  return rec


def _obs_arrays(images: dict, joint, gripper, eef_pos, eef_quat) -> dict[str, np.ndarray]:
  ori = fmt.quat_to_axis_angle(eef_quat)
  out = dict(images)
  out.update(joint_states=joint, gripper_states=gripper, ee_pos=eef_pos, ee_ori=ori,
             ee_states=np.concatenate([eef_pos, ori], axis=-1))
  return out


def episode_from_rollout(rec: dict[str, np.ndarray], final_obs: dict[str, np.ndarray],
                         b: int, length: int, success: bool, attrs: dict) -> fmt.Episode:
  """Slices world `b`'s first `length` steps out of host records ([T, B, ...]) into an Episode."""
  r = {k: v[:length, b] for k, v in rec.items()}
  states = np.concatenate([r["time"][:, None], r["qpos"], r["qvel"]], axis=1)
  robot = np.concatenate([r["gripper_qpos"], r["eef_pos"], r["eef_quat"]], axis=1)
  images = {v: r[v] for v in IMAGE_OBS.values() if v in r}
  f = {k: v[b:b + 1] for k, v in final_obs.items()}
  final_images = {IMAGE_OBS[k]: f[k] for k in IMAGE_OBS if k in f}
  return fmt.Episode(
    actions=r["action"], states=states, robot_states=robot,
    obs=_obs_arrays(images, r["joint_pos"], r["gripper_qpos"], r["eef_pos"], r["eef_quat"]),
    final_obs=_obs_arrays(final_images, f["joint_pos"], f["gripper_qpos"], f["eef_pos"],
                          f["eef_quat"]),
    gripper_accum=r["gripper_accum"], success=success, attrs=attrs)


class _NoisyPolicy:
  """Adds N(0, std^2) to the arm dims of another policy's actions (diversity across attempts)."""

  def __init__(self, policy, std: float):
    self.policy, self.std = as_policy(policy), float(std)

  def init(self, obs, key):
    return self.policy.init(obs, key)

  def __call__(self, carry, obs, key):
    key, noise_key = jax.random.split(key)
    carry, action = self.policy(carry, obs, key)
    noise = self.std * jax.random.normal(noise_key, action.shape)
    return carry, jnp.clip(action + noise.at[:, -1].set(0.0), -1.0, 1.0)


def model_bytes(m: mujoco.MjModel) -> bytes:
  buf = np.zeros(mujoco.mj_sizeModel(m), np.uint8)
  mujoco.mj_saveModel(m, None, buf)
  return buf.tobytes()


def file_attributes(env: MjxEnv, *, task_id: int, policy_name: str, seed: int, max_steps: int,
                    num_noop: int, action_noise: float, keep_failed: bool) -> dict[str, Any]:
  """/data attributes of a task file: LIBERO's (section 7.1) and ours (docs/dataset_format.md)."""
  base = env.unwrapped
  cfg, problem, m = base.config, base.problem, base.mj_model
  from mjx_envs.tasks import suites  # pylint: disable=import-outside-toplevel

  bddl = suites.bddl_path(base.suite, base.task)
  with open(bddl) as f:
    bddl_text = f.read()
  convention = "opengl" if cfg.libero_image_convention else "opencv"
  env_kwargs = {"camera_names": list(cfg.render_cameras), "camera_heights": cfg.image_size,
                "camera_widths": cfg.image_size, "control_freq": round(1.0 / cfg.ctrl_dt),
                "controller": "OSC_POSE", "sim_dt": cfg.sim_dt}
  return {
    "format": fmt.FORMAT, "format_version": fmt.FORMAT_VERSION,
    "env_name": problem.problem, "macros_image_convention": convention,
    "problem_info": json.dumps({"problem_name": problem.problem.lower(),
                                "domain_name": problem.domain,
                                "language_instruction": problem.language}),
    "bddl_file_name": os.path.relpath(bddl, os.path.dirname(suites.BDDL_DIR)),
    "bddl_file_content": bddl_text,
    "env_args": json.dumps({"type": "mjx_envs", "env_name": f"{base.suite}/{base.task}",
                            "problem_name": problem.problem, "env_kwargs": env_kwargs}),
    "suite": base.suite, "task_name": base.task, "task_id": int(task_id),
    "language": base.language, "bddl_language": problem.language,
    "policy": policy_name, "seed": int(seed), "max_steps": int(max_steps),
    "num_noop": int(num_noop), "action_noise": float(action_noise),
    "keep_failed": bool(keep_failed), "image_size": int(cfg.image_size),
    "nq": int(m.nq), "nv": int(m.nv), "state_layout": "time, qpos[nq], qvel[nv]",
    "init_row_layout": "qpos[nq], then per mocap fixture: pos[3], quat wxyz[4]",
  }


def collect_task(
  env: MjxEnv,
  policy: Any,
  *,
  num_episodes: int,
  out_dir: str,
  policy_name: str,
  task_id: int = -1,
  batch_size: int = 50,
  seed: int = 0,
  max_steps: int | None = None,
  num_noop: int = NUM_NOOP_STEPS,
  keep_failed: bool = False,
  max_attempts: int | None = None,
  action_noise: float = 0.0,
  compression: str = "gzip",
  on_chunk: Callable[[int, int], None] | None = None,
  cache: dict | None = None,
) -> TaskSummary:
  """Collects until the task file holds `num_episodes` demos (or attempts run out).

  Args:
    env: a `LiberoTaskEnv` rendering both cameras (`render_cameras=("agentview", "wrist")`).
    policy: a `rollout.Policy` or `fn(obs, key) -> action` (the scripted expert).
    num_episodes: demos wanted in the file (existing ones count: re-running resumes).
    out_dir: dataset root; the file is `<out_dir>/<suite>/<task>_demo.hdf5`.
    policy_name: recorded, and checked on resume.
    task_id: the task's index in its suite.
    batch_size: worlds per chunk (fixed: the last chunk is padded, one compile per task).
    seed: PRNG seed of the run (see the module docstring).
    max_steps: policy steps per episode (default the env's `episode_length`).
    num_noop: settle steps.
    keep_failed: also store failed attempts (attr `success` False, no reward at the end).
    max_attempts: attempts allowed in the file in total (default 4 * num_episodes).
    action_noise: std of Gaussian noise on the arm actions (recorded actions include it).
    compression: image compression ("gzip" level 1, "lzf" or "none").
    on_chunk: called with (demos kept by this chunk, attempts of this chunk).
    cache: a dict shared across calls: tasks with the same `rollout.structure_key` and policy
      object reuse one compiled rollout (all LIBERO-Spatial tasks compile once).

  Returns:
    A `TaskSummary`.

  Raises:
    DatasetFileError: the existing file was made with other settings.
  """
  base = env.unwrapped
  rows = np.asarray(base.init_states)
  max_steps = int(max_steps or base.config.episode_length)
  max_attempts = int(max_attempts if max_attempts is not None else 4 * num_episodes)
  attrs = file_attributes(env, task_id=task_id, policy_name=policy_name, seed=seed,
                          max_steps=max_steps, num_noop=num_noop, action_noise=action_noise,
                          keep_failed=keep_failed)
  path = fmt.demo_file_path(out_dir, base.suite, base.task)
  fmt.remove_stale_temporaries(path)
  progress = fmt.read_progress(path, {k: attrs[k] for k in fmt.RESUME_KEYS})
  have, attempt = progress["num_demos"], progress["next_attempt"]
  start_demos, run_attempts, run_successes = have, 0, 0
  def build():
    noisy = _NoisyPolicy(policy, action_noise) if action_noise > 0 else policy
    return Rollout(env, noisy, max_steps=max_steps, num_noop=num_noop, record=record_step)

  rollout = None
  nq, nv = base.mj_model.nq, base.mj_model.nv
  mjb = model_bytes(base.mj_model)
  key = jax.random.PRNGKey(seed)
  while have < num_episodes and attempt < max_attempts:
    if rollout is None:
      settings = ("collect", max_steps, num_noop, float(action_noise))
      rollout = shared_rollout(cache, env, policy, settings, build)
    n = min(batch_size, max_attempts - attempt)
    attempts = attempt + np.arange(batch_size)  # padded past n; those worlds are dropped
    index = attempts % rows.shape[0]
    out = rollout(jnp.asarray(rows[index]), jnp.asarray(index, jnp.int32),
                  jax.random.fold_in(key, attempt))
    success = np.asarray(out.success)
    steps = np.asarray(out.steps)
    rec = jax.tree.map(np.asarray, out.records)
    final = jax.tree.map(np.asarray, out.final_state.obs)
    demos, tried = [], n
    for b in range(n):
      if have + len(demos) >= num_episodes:
        tried = b  # the rest of the chunk counts as not attempted: a re-run may use them
        break
      if not (success[b] or keep_failed):
        continue
      row = rows[index[b]].astype(np.float64)
      demo_attrs = {"init_index": int(index[b]), "attempt": int(attempts[b]), "init_row": row,
                    "init_state": np.concatenate([[0.0], row[:nq], np.zeros(nv)])}
      demos.append(episode_from_rollout(rec, final, b, int(steps[b]), bool(success[b]),
                                        demo_attrs))
    ok = int(success[:tried].sum())
    run_attempts, run_successes, attempt = run_attempts + tried, run_successes + ok, attempt + tried
    progress = {"next_attempt": attempt, "attempts": progress["attempts"] + tried,
                "attempt_successes": progress["attempt_successes"] + ok}
    fmt.append_demos(path, demos, attrs, progress, model_mjb=mjb, compression=compression)
    have += len(demos)
    if on_chunk is not None:
      on_chunk(len(demos), tried)
  final_progress = fmt.read_progress(path) if os.path.exists(path) else {"total": 0}
  return TaskSummary(
    suite=base.suite, task=base.task, path=path, episodes=have, new_episodes=have - start_demos,
    attempts=run_attempts, successes=run_successes, frames=final_progress["total"],
    bytes=os.path.getsize(path) if os.path.exists(path) else 0)


__all__ = ["IMAGE_OBS", "TaskSummary", "collect_task", "episode_from_rollout", "file_attributes",
           "model_bytes", "record_step"]
