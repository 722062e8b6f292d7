"""ManipulationEnv: observations, hooks, determinism, errors, a 200-step random-action run."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_envs import collision, manipulation, wrappers
from mjx_envs.manipulation import ManipulationEnv
from mjx_envs.robot import panda, panda_params, scene


@pytest.fixture(scope="module")
def model():
  return scene.make_panda_model("tabletop", with_box=True)


@pytest.fixture(scope="module")
def env(model):
  return ManipulationEnv(model, render_cameras=())


class LiftEnv(ManipulationEnv):
  """A task subclass: success once the box is 5 cm above its start; exposes the box pose."""

  def __init__(self, mj_model, **overrides):
    super().__init__(mj_model, **overrides)
    self._box = mj_model.body(scene.BOX_BODY).id
    self._start_z = scene.box_position("tabletop")[2]

  def _success(self, data):
    return data.xpos[self._box][2] > self._start_z + 0.05

  def _extra_obs(self, data):
    return {"privileged/box_pos": data.xpos[self._box]}


def test_observation_size_and_dtypes(env):
  assert env.action_size == 7 and env.n_substeps == 25
  assert env.observation_size == {
    "joint_pos": (7,), "eef_pos": (3,), "eef_quat": (4,), "gripper_qpos": (2,),
  }
  state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
  assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(state.obs))
  assert state.reward.shape == () and state.done.shape == ()


def test_hooks_success_and_privileged_obs(model):
  env = LiftEnv(model, render_cameras=())
  assert env.observation_size["privileged/box_pos"] == (3,)
  state = jax.jit(env.reset)(jax.random.PRNGKey(0))
  box_pos = state.obs["privileged/box_pos"]
  np.testing.assert_allclose(box_pos, scene.box_position("tabletop"), atol=1e-6)
  assert float(state.done) == 0.0 and not bool(state.info["success"])
  # Lift the box by hand: success is evaluated on the data the obs come from.
  qpos = np.asarray(state.data.qpos).copy()
  qpos[9 + 2] += 0.2
  lifted = jax.jit(env.reset_to)(jnp.asarray(qpos), jax.random.PRNGKey(1))
  assert bool(lifted.info["success"])


def test_reset_is_deterministic_and_matches_libero_start(env):
  reset = jax.jit(env.reset)
  a, b = reset(jax.random.PRNGKey(7)), reset(jax.random.PRNGKey(7))
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(x, y)
  np.testing.assert_allclose(a.obs["joint_pos"], panda.INIT_ARM_QPOS, atol=1e-6)
  np.testing.assert_allclose(a.obs["gripper_qpos"], panda.INIT_FINGER_QPOS, atol=1e-6)
  np.testing.assert_allclose(a.obs["eef_quat"], [0.9996, 0.0, -0.0284, 0.0], atol=1e-3)
  np.testing.assert_allclose(a.info["gripper_accum"], [0.0, 0.0])
  # Finger servos start at the accumulator's half-open targets.
  np.testing.assert_allclose(a.data.ctrl[7:], [0.02, -0.02], atol=1e-7)


def test_bad_inputs_name_the_problem(model, env):
  with pytest.raises(ValueError, match=r"qpos has shape \(5,\), expected \(16,\)"):
    env.reset_to(jnp.zeros(5), jax.random.PRNGKey(0))
  state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))  # shapes only: no eager MJX
  with pytest.raises(ValueError, match=r"action has shape \(6,\)"):
    jax.eval_shape(env.step, state, jnp.zeros(6))
  with pytest.raises(KeyError, match="image_sise"):
    ManipulationEnv(model, image_sise=64)
  with pytest.raises(ValueError, match="no camera 'top'"):
    ManipulationEnv(model, render_cameras=("top",))
  with pytest.raises(ValueError, match="sim_dt"):
    ManipulationEnv(model, render_cameras=(), sim_dt=0.005)
  with pytest.raises(ValueError, match="not a multiple"):
    ManipulationEnv(model, render_cameras=(), ctrl_dt=0.051)
  spec = mujoco.MjSpec()
  spec.worldbody.add_geom(size=[1, 1, 0.1], type=mujoco.mjtGeom.mjGEOM_PLANE)
  spec.option.timestep = 0.002
  with pytest.raises(KeyError, match="robot0_joint1"):
    ManipulationEnv(spec.compile(), render_cameras=())


def test_camera_observations_shapes_and_libero_flip(model):
  pytest.importorskip("mjx_envs.render", reason="renderer (another helper's module) not present")
  kwargs = dict(image_size=32, shadows=False)
  up = ManipulationEnv(model, **kwargs)
  down = ManipulationEnv(model, libero_image_convention=True, **kwargs)
  sizes = up.observation_size
  assert sizes["agentview_image"] == (32, 32, 3) and sizes["wrist_image"] == (32, 32, 3)
  a = jax.jit(up.reset)(jax.random.PRNGKey(0))
  b = jax.jit(down.reset)(jax.random.PRNGKey(0))
  assert a.obs["agentview_image"].dtype == jnp.uint8
  np.testing.assert_array_equal(b.obs["agentview_image"], a.obs["agentview_image"][::-1])
  np.testing.assert_array_equal(b.obs["wrist_image"], a.obs["wrist_image"][::-1])
  assert np.asarray(a.obs["agentview_image"]).std() > 0  # not a blank frame


N_WORLDS, N_STEPS, EPISODE = 8, 200, 50


@pytest.fixture(scope="module")
def random_rollout(env):
  """8 worlds, 200 uniformly random actions under jit, auto-reset every 50 steps."""
  benv = wrappers.wrap_for_training(env, episode_length=EPISODE)
  state0 = jax.jit(benv.reset)(jax.random.split(jax.random.PRNGKey(0), N_WORLDS))
  actions = jax.random.uniform(jax.random.PRNGKey(1), (N_STEPS, N_WORLDS, 7), minval=-1, maxval=1)

  @jax.jit
  def rollout(state, actions):
    def body(state, action):
      state = benv.step(state, action)
      return state, (state.data.qpos, state.data.qvel, state.done, state.info["gripper_accum"],
                     state.obs["eef_pos"])

    return jax.lax.scan(body, state, actions)

  final, traj = rollout(state0, actions)
  return state0, final, [np.asarray(x) for x in traj]


def test_random_actions_no_nan_and_physical(random_rollout):
  _, final, (qpos, qvel, done, accum, eef) = random_rollout
  assert np.all(np.isfinite(qpos)) and np.all(np.isfinite(qvel)) and np.all(np.isfinite(eef))
  for leaf in jax.tree.leaves(final.obs):
    assert np.all(np.isfinite(np.asarray(leaf)))
  lo, hi = np.array(panda_params.JOINT_LIMITS).T
  # Joint limits are soft constraints: allow 0.05 rad of penetration under full-speed thrashing.
  assert np.all(qpos[..., :7] > lo - 0.05) and np.all(qpos[..., :7] < hi + 0.05)
  assert np.all(qpos[..., 7] > -2e-3) and np.all(qpos[..., 7] < 0.042)
  # The box never falls through the table top (its centre stays >= 1 cm above it).
  assert np.all(qpos[..., 9 + 2] > 0.90 + 0.01)
  assert np.all(np.abs(accum) <= 1.0)
  print("max |qvel| of the arm [rad/s]:", np.abs(qvel[..., :7]).max())


def test_auto_reset_restores_data_and_gripper_state(random_rollout):
  state0, _, (qpos, _, done, accum, _) = random_rollout
  # Truncation at 50 steps, then back to the cached first state (including the gripper accumulator).
  np.testing.assert_array_equal(done[EPISODE - 1], np.ones(N_WORLDS))
  assert not done[: EPISODE - 1].any()
  np.testing.assert_allclose(qpos[EPISODE - 1], np.asarray(state0.data.qpos), atol=1e-6)
  np.testing.assert_allclose(accum[EPISODE - 1], 0.0)
  assert np.abs(qpos[EPISODE - 2] - np.asarray(state0.data.qpos)).max() > 0.05  # it had moved


def test_default_config_is_liberos():
  cfg = manipulation.ManipulationConfig()
  assert cfg.ctrl_dt / cfg.sim_dt == pytest.approx(25)
  assert cfg.osc.kp == 150 and cfg.osc.max_dpos == 0.05 and cfg.osc.max_drot == 0.5
  assert cfg.render_cameras == ("agentview", "wrist") and cfg.image_size == 128
  assert not cfg.libero_image_convention


def test_reset_to_places_mocap_fixtures():
  spec = scene.make_panda_spec("tabletop", with_box=False)
  fixture = spec.worldbody.add_body(name="fixture", mocap=True, pos=[0.1, 0.2, 0.95])
  geom = fixture.add_geom(name="fixture_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.05] * 3)
  collision.apply(geom, collision.Category.STATIC)
  m = spec.compile()
  env = ManipulationEnv(m, render_cameras=())
  qpos = env._initial_qpos(None)
  pos = jnp.array([[-0.1, -0.2, 0.96]])
  quat = jnp.array([[np.cos(0.3), 0.0, 0.0, np.sin(0.3)]])
  state = jax.jit(env.reset_to)(qpos, jax.random.PRNGKey(0), mocap_pos=pos, mocap_quat=quat)
  g = m.geom("fixture_geom").id
  # Kinematics ran on the new pose: the fixture geom is where its mocap body was put.
  np.testing.assert_allclose(state.data.geom_xpos[g], pos[0], atol=1e-6)
  np.testing.assert_allclose(state.data.xquat[m.body("fixture").id], quat[0], atol=1e-6)
  with pytest.raises(ValueError, match=r"mocap_pos has shape \(2, 3\), expected \(1, 3\)"):
    env.reset_to(qpos, jax.random.PRNGKey(0), mocap_pos=jnp.zeros((2, 3)))
