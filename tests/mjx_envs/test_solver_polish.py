"""`control.stepping.solve` (Newton + CG polish) against C MuJoCo's converged float64 solve.

`data/libero10_task0_pinch_substeps.npz` holds two substep states (qpos, qvel, ctrl,
qacc_warmstart; float32, [2, ...]) from an expert rollout of LIBERO-10 task 0 ("put both the
alphabet soup and the tomato sauce in the basket", initial state 3, control step 47, substeps 1
and 19): the soup is being pinched among eight other groceries and the basket, 34 contacts. On
them MJX-JAX's float32 Newton stalled after one iteration (cap 8 or 100): on the second in every
compile we ran (the soup's angular velocity 2.2 rad/s off after one substep), on the first in some
(1.4 rad/s). C MuJoCo converges in 4-5 iterations.
"""

import copy
import functools
import pathlib

import jax
import mujoco
from mujoco import mjx
import numpy as np
import pytest

import mjx_envs
from mjx_envs.control import stepping
from mjx_envs.manipulation import ManipulationConfig

DATA = pathlib.Path(__file__).parent / "data" / "libero10_task0_pinch_substeps.npz"
POLISH = ManipulationConfig().solver_polish_iterations
TASK = "libero_10/LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket"


@pytest.fixture(scope="module")
def scene():
  env = mjx_envs.load(TASK, render_cameras=())
  return env.mj_model, dict(np.load(DATA))


def _data(m, states, i):
  d = mujoco.MjData(m)
  d.qpos[:] = states["qpos"][i]
  d.qvel[:] = states["qvel"][i]
  d.ctrl[:] = states["ctrl"][i]
  mujoco.mj_forward(m, d)
  d.qacc_warmstart[:] = states["qacc_warmstart"][i]
  return d


def test_saved_states_fit_the_scene(scene):
  m, states = scene
  assert states["qpos"].shape == (2, m.nq)
  assert states["qvel"].shape == states["qacc_warmstart"].shape == (2, m.nv)
  assert states["ctrl"].shape == (2, m.nu)


def test_polished_solve_matches_c_mujoco_where_newton_stalls(scene):
  m, states = scene
  ref_model = copy.copy(m)
  ref_model.opt.iterations, ref_model.opt.ls_iterations = 100, 50
  mx = mjx.put_model(m)

  @functools.partial(jax.jit, static_argnums=2)
  def one_step(dx, ctrl, polish):
    return stepping.step(mx, dx, lambda d: ctrl, polish).qvel

  for i in range(states["qpos"].shape[0]):
    d = _data(m, states, i)
    ref = _data(ref_model, states, i)
    mujoco.mj_step(ref_model, ref)
    assert ref.solver_niter[0] < 20  # C MuJoCo converges well inside its cap here
    dx = mjx.put_data(m, d)
    ctrl = dx.ctrl
    newton = np.asarray(one_step(dx, ctrl, 0))
    polished = np.asarray(one_step(dx, ctrl, POLISH))
    err_newton = np.abs(newton - ref.qvel).max()
    err_polished = np.abs(polished - ref.qvel).max()
    print(f"state {i}: max |qvel - C| Newton only {err_newton:.3g}, polished {err_polished:.3g}")
    # The env's 32 CG iterations from Newton's answer came within 0.003 / 0.08-0.12 rad/s of C in
    # different compiles; the bound leaves room for XLA rounding, far below Newton's 2.2 rad/s kick.
    assert np.isfinite(polished).all()
    assert err_polished < 0.2
    assert err_polished <= err_newton + 1e-3


def test_polish_leaves_an_easy_contact_as_newton_solved_it():
  # A ball resting on the floor: Newton converges, so the polish must not move the answer.
  m = mujoco.MjModel.from_xml_string(
    '<mujoco><option cone="elliptic" impratio="20"/><worldbody><geom type="plane" size="1 1 .1"/>'
    '<body pos="0 0 .099"><freejoint/><geom size=".1" mass=".1"/></body></worldbody></mujoco>'
  )
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  mx, dx = mjx.put_model(m), mjx.put_data(m, d)
  assert dx._impl.efc_J.size > 0  # pylint: disable=protected-access  # the solver runs
  a = np.asarray(stepping.step(mx, dx, lambda d: d.ctrl, 0).qacc)
  b = np.asarray(stepping.step(mx, dx, lambda d: d.ctrl, POLISH).qacc)
  np.testing.assert_allclose(b, a, atol=1e-3)
  assert a[2] > -1.0  # the contact holds the ball up (free fall: -9.81)


def test_negative_polish_iterations_are_rejected():
  with pytest.raises(ValueError, match="solver_polish_iterations"):
    mjx_envs.load(TASK, render_cameras=(), solver_polish_iterations=-1)
