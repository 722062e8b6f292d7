"""`ManipulationEnv`: the Panda + OSC_POSE env every LIBERO-style task builds on.

One control step (20 Hz) = 25 physics substeps of 2 ms in one `lax.scan`. The OSC goal is set once
per control step from the current grip-site pose; torques and the gripper accumulator update every
substep (`shared/specs/libero.md` section 5.1).

Action: [7] in [-1, 1] = (dx, dy, dz, drx, dry, drz, gripper), world-frame deltas scaled by
0.05 m / 0.5 rad; gripper +1 closes, -1 opens, 0 holds.

Observations (dict):
  joint_pos      [7]  float32  arm joints [rad]
  eef_pos        [3]  float32  grip-site world position [m] (robosuite's robot0_eef_pos)
  eef_quat       [4]  float32  orientation of body robot0_right_hand, **xyzw** (robosuite's)
  gripper_qpos   [2]  float32  finger joints (open ~ (+0.039, -0.039), closed ~ 0)
  <cam>_image    [H, W, 3] uint8  for each entry of `render_cameras` ("agentview", "wrist"),
                 upright (row 0 = top) unless `libero_image_convention`: LIBERO's bottom row first
  privileged/... from the `_extra_obs` hook (object state for scripted experts)

Task subclasses override the hooks `_initial_qpos(rng)`, `_success(data)` and `_extra_obs(data)`
and may add `info` entries by extending `reset_to` / `step`. `reward` = `done` = success (float32);
truncation at `episode_length` is `wrappers.EpisodeWrapper`'s job (the config only records it).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
import numpy as np

from mjx_envs import base
from mjx_envs.control import gripper, osc, stepping
from mjx_envs.robot import panda

# render_cameras aliases -> model camera names; any other entry is taken as a camera name itself.
CAMERA_ALIASES = {"agentview": "agentview", "wrist": panda.WRIST_CAMERA}


@dataclasses.dataclass(frozen=True)
class ManipulationConfig:
  """Settings of a `ManipulationEnv` (override with keyword arguments)."""

  # Control period [s]: LIBERO runs at 20 Hz (keep it: 10 Hz halves VLA success rates).
  ctrl_dt: float = 0.05
  # Physics timestep [s]; must equal the model's `opt.timestep` (the arena sets 0.002).
  sim_dt: float = 0.002
  # Max policy steps per episode (LIBERO-Spatial 220, -Object 280); used by EpisodeWrapper users.
  episode_length: int = 220
  # Cameras rendered into observations: "agentview", "wrist" or model camera names; () = state only.
  render_cameras: tuple[str, ...] = ("agentview", "wrist")
  # Square image side [px]: 128 (LIBERO-native) or 256 (OpenVLA/openpi).
  image_size: int = 128
  # True: LIBERO's raw upside-down images (bottom row first); False: upright.
  libero_image_convention: bool = False
  # Cast shadow rays from the light in the renderer.
  shadows: bool = True
  # Operational-space controller gains and action scaling.
  osc: osc.OscConfig = osc.OscConfig()
  # Gripper accumulator change per substep (robosuite 0.01: 8 control steps for a full swing).
  gripper_speed: float = gripper.SPEED
  # Posture of the OSC nullspace term: LIBERO's nominal init joints, not the reset joints.
  nominal_arm_qpos: tuple[float, ...] = tuple(float(x) for x in panda.INIT_ARM_QPOS)
  # MJX backend: "jax" (CPU and GPU, the project default).
  impl: str = "jax"
  # Conjugate-gradient iterations after each Newton constraint solve (`control.stepping.solve`:
  # float32 Newton can stall in crowded contact scenes); 0 = MJX's Newton only.
  solver_polish_iterations: int = 32


class ManipulationEnv(base.MjxEnv):
  """Panda manipulation env over a compiled scene that contains `robot.panda.add_panda`'s robot.

  Args:
    mj_model: the compiled scene.
    config: a `ManipulationConfig` (default: `default_config()`).
    **overrides: config fields to replace, e.g. `render_cameras=()`.

  Raises:
    KeyError: unknown override, or a Panda element missing from the model.
    ValueError: inconsistent timing, or an unknown camera.
  """

  def __init__(self, mj_model: mujoco.MjModel, config: Any = None, **overrides: Any):
    config = base.override_config(config or self.default_config(), overrides)
    super().__init__(config)
    if abs(mj_model.opt.timestep - config.sim_dt) > 1e-9:
      raise ValueError(
        f"config.sim_dt={config.sim_dt} but the model's opt.timestep={mj_model.opt.timestep}"
      )
    n_substeps = config.ctrl_dt / config.sim_dt
    if abs(n_substeps - round(n_substeps)) > 1e-6 or round(n_substeps) < 1:
      raise ValueError(f"ctrl_dt={config.ctrl_dt} is not a multiple of sim_dt={config.sim_dt}")
    if config.solver_polish_iterations < 0:
      raise ValueError(
        f"solver_polish_iterations must be >= 0, got {config.solver_polish_iterations}"
      )
    if len(config.nominal_arm_qpos) != 7:
      raise ValueError(f"nominal_arm_qpos needs 7 joints, got {len(config.nominal_arm_qpos)}")
    self._n_substeps = int(round(n_substeps))
    self._mj_model = mj_model
    self._mjx_model = mjx.put_model(mj_model, impl=config.impl)
    self._arm = osc.ArmIndices.from_model(mj_model)
    self._nominal = np.asarray(config.nominal_arm_qpos, np.float32)
    self._cameras = tuple(CAMERA_ALIASES.get(c, c) for c in config.render_cameras)
    for alias, cam in zip(config.render_cameras, self._cameras):
      if mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, cam) < 0:
        raise ValueError(f"render_cameras entry {alias!r}: the model has no camera {cam!r}")
    self._renderer = None
    if self._cameras:
      try:
        from mjx_envs import render  # pylint: disable=import-outside-toplevel
      except ImportError as e:
        raise ImportError(
          "camera observations need mjx_envs.render; pass render_cameras=() for state only"
        ) from e
      self._renderer = render.Renderer(
        mj_model, self._cameras, config.image_size, config.image_size, shadows=config.shadows
      )

  @classmethod
  def default_config(cls) -> ManipulationConfig:
    return ManipulationConfig()

  @property
  def action_size(self) -> int:
    return 7

  @property
  def n_substeps(self) -> int:
    return self._n_substeps

  @property
  def arm(self) -> osc.ArmIndices:
    """Static addresses of the Panda's joints, actuators, grip site and hand."""
    return self._arm

  # ---- hooks for task subclasses -------------------------------------------------------------

  def _initial_qpos(self, rng: jax.Array) -> jax.Array:
    """[nq] initial qpos; default: model qpos0 with LIBERO's nominal robot joints."""
    del rng
    qpos = np.array(self._mj_model.qpos0, np.float32)
    qpos[self._arm.qpos_adr] = panda.INIT_ARM_QPOS
    qpos[self._arm.finger_qpos_adr] = panda.INIT_FINGER_QPOS
    return jnp.asarray(qpos)

  def _success(self, data: mjx.Data) -> jax.Array:
    """bool[] task success of a state; the base env never succeeds."""
    del data
    return jnp.zeros((), bool)

  def _extra_obs(self, data: mjx.Data) -> dict[str, jax.Array]:
    """Extra observations merged into obs, e.g. {"privileged/<obj>_pos": [3]}."""
    del data
    return {}

  # ---- env API ---------------------------------------------------------------------------------

  def reset(self, rng: jax.Array) -> base.State:
    rng, qpos_rng = jax.random.split(rng)
    return self.reset_to(self._initial_qpos(qpos_rng), rng)

  def reset_to(
    self,
    qpos: jax.Array,
    rng: jax.Array,
    *,
    mocap_pos: jax.Array | None = None,
    mocap_quat: jax.Array | None = None,
  ) -> base.State:
    """Starts an episode at `qpos` with zero velocity.

    The gripper accumulator starts at 0 (servo targets half open, as robosuite after a hard reset);
    LIBERO's protocol then sends gripper -1 during its no-op steps.

    `step` relies on the data carrying position- and velocity-stage results for its own state
    (`control.stepping`); this method establishes that with `mjx.forward`. Code that edits the data
    of a State afterwards must call `control.stepping.position_velocity(mjx_model, data)` again.

    Args:
      qpos: [nq] joint positions (robot, then object free joints, then fixture joints).
      rng: PRNG key, kept in `info["rng"]`.
      mocap_pos: optional [nmocap, 3] poses of mocap bodies (e.g. fixtures placed per episode).
      mocap_quat: optional [nmocap, 4] (wxyz) orientations of mocap bodies.

    Returns:
      The first State (reward 0, done 0).
    """
    qpos = jnp.asarray(qpos, jnp.float32)
    if qpos.shape != (self._mj_model.nq,):
      raise ValueError(f"reset_to: qpos has shape {qpos.shape}, expected ({self._mj_model.nq},)")
    accum = jnp.zeros(2, jnp.float32)
    data = mjx.make_data(self._mj_model, impl=self._config.impl)
    ctrl = data.ctrl.at[self._arm.finger_actuator_ids].set(gripper.finger_targets(accum))
    data = data.replace(qpos=qpos, qvel=jnp.zeros_like(data.qvel), ctrl=ctrl)
    for name, value, width in (("mocap_pos", mocap_pos, 3), ("mocap_quat", mocap_quat, 4)):
      if value is None:
        continue
      value = jnp.asarray(value, jnp.float32)
      if value.shape != (self._mj_model.nmocap, width):
        raise ValueError(
          f"reset_to: {name} has shape {value.shape}, expected ({self._mj_model.nmocap}, {width})"
        )
      data = data.replace(**{name: value})
    data = mjx.forward(self._mjx_model, data)
    success = self._success(data)
    info = {"rng": rng, "gripper_accum": accum, "success": success}
    zero = jnp.zeros((), jnp.float32)
    return base.State(
      data=data, obs=self._get_obs(data), reward=zero, done=zero,
      metrics={"success": zero}, info=info,
    )

  def step(self, state: base.State, action: jax.Array) -> base.State:
    """One 20 Hz control step.

    Args:
      state: current State.
      action: [7] in [-1, 1] (clipped).

    Returns:
      The next State; `reward` = `done` = success after the step (float32).
    """
    cfg, m, arm = self._config, self._mjx_model, self._arm
    action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
    if action.shape != (self.action_size,):
      raise ValueError(f"step: action has shape {action.shape}, expected ({self.action_size},)")
    d = state.data
    goal_pos, goal_mat = osc.compute_goal(
      d.site_xpos[arm.site_id], d.site_xmat[arm.site_id], action[:6], cfg.osc
    )
    nominal = jnp.asarray(self._nominal)

    def substep(carry, _):
      d, accum = carry
      accum = gripper.accumulate(accum, action[6], cfg.gripper_speed)

      def ctrl_fn(d: mjx.Data) -> jax.Array:
        tau = osc.osc_torques(m, d, goal_pos, goal_mat, nominal, arm, cfg.osc)
        ctrl = d.ctrl.at[arm.actuator_ids].set(tau)
        return ctrl.at[arm.finger_actuator_ids].set(gripper.finger_targets(accum))

      return (stepping.step(m, d, ctrl_fn, cfg.solver_polish_iterations), accum), None

    (d, accum), _ = jax.lax.scan(
      substep, (d, state.info["gripper_accum"]), None, length=self._n_substeps
    )
    success = self._success(d)
    reward = success.astype(jnp.float32)
    return state.replace(
      data=d,
      obs=self._get_obs(d),
      reward=reward,
      done=reward,
      metrics={**state.metrics, "success": reward},
      info={**state.info, "gripper_accum": accum, "success": success},
    )

  def _get_obs(self, d: mjx.Data) -> dict[str, jax.Array]:
    arm = self._arm
    quat = d.xquat[arm.hand_body]
    obs = {
      "joint_pos": d.qpos[arm.qpos_adr],
      "eef_pos": d.site_xpos[arm.site_id],
      "eef_quat": jnp.concatenate([quat[1:], quat[:1]]),  # wxyz -> xyzw, as robosuite
      "gripper_qpos": d.qpos[arm.finger_qpos_adr],
    }
    if self._renderer is not None:
      rgb = self._renderer.render_data(d)["rgb"]  # [n_cam, H, W, 3] uint8, upright
      for i, alias in enumerate(self._config.render_cameras):
        image = rgb[i]
        if self._config.libero_image_convention:
          image = image[::-1]  # OpenGL read-back order: bottom row first
        obs[f"{alias}_image"] = image
    obs.update(self._extra_obs(d))
    return obs
