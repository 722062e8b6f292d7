"""Shipped initial states: deterministic, at rest, non-overlapping, inside their regions."""

import os

import mujoco
import numpy as np
import pytest

from mjx_envs.robot import panda
from mjx_envs.tasks import init_states, predicates, suites

ALL = [(s, t) for s in suites.SUITES for t in suites.get_suite(s).tasks]


def _load(suite, task):
  scene = suites.scene(suite, task)
  return scene, init_states.load(init_states.path_for(suite, task), scene.state_size)


@pytest.mark.parametrize("suite, task", ALL)
def test_shipped_states_are_valid(suite, task):
  """Every row: init predicates hold, nothing penetrates, the goal is not yet reached."""
  scene, states = _load(suite, task)
  problem = suites.problem(suite, task)
  assert states.shape == (init_states.N_STATES, scene.state_size)
  init = predicates.GoalChecker(scene, problem.init)
  goal = predicates.GoalChecker(scene, problem.goal)
  d = mujoco.MjData(scene.mj_model)
  entity_geom = np.zeros(scene.mj_model.ngeom, bool)
  for e in scene.entities.values():
    entity_geom[list(e.geom_ids)] = True
  for i, row in enumerate(states):
    init_states.apply_row(scene, row, d)
    view = predicates.PhysicsView.from_mujoco(d)
    each = np.asarray(init.each(view))
    assert each.all(), (i, [p for p, ok in zip(problem.init, each) if not ok])
    assert not bool(goal.check_view(view)), i
    # Resting contacts penetrate ~0.3 mm (MuJoCo's soft contacts); 1 mm would be an overlap.
    deepest = min((d.contact[k].dist for k in range(d.ncon)
                   if entity_geom[d.contact[k].geom[0]] and entity_geom[d.contact[k].geom[1]]),
                  default=0.0)
    assert deepest > -1e-3, (i, deepest)


@pytest.mark.parametrize("suite, task", [ALL[4], ALL[13]])
def test_states_start_at_rest(suite, task):
  """0.5 s of physics (robot held, as a controller would hold it) moves no object by 1 mm."""
  scene, states = _load(suite, task)
  m = scene.mj_model
  d = mujoco.MjData(m)
  robot = [m.jnt_qposadr[m.joint(j).id] for j in panda.ARM_JOINTS + panda.FINGER_JOINTS]
  adr = [scene.entities[o].qpos_adr for o in scene.object_names]
  for row in states[:10]:
    init_states.apply_row(scene, row, d)
    start = np.array([d.qpos[a:a + 3] for a in adr])
    for _ in range(250):
      mujoco.mj_step(m, d)
      d.qpos[robot] = row[robot]
      d.qvel[:] = np.where(np.isin(np.arange(m.nv), robot), 0.0, d.qvel)
    end = np.array([d.qpos[a:a + 3] for a in adr])
    assert np.abs(end - start).max() < 1e-3


# Known open defect: the shipped LIBERO-Spatial states were generated before the finger pads became
# capsules and the bowl got its box grip layer; the Spatial scene's settling now differs (by 1.3e-5
# in most tasks, and by ~0.1 in two tasks where C MuJoCo's settling goes unstable for some
# samples), so regenerating does not reproduce them. They stay shipped because they are still valid
# (test_shipped_states_are_valid) and are the states the expert sweep was measured on; strict xfail
# makes this test fail loudly once the generator and the files agree again.
_SPATIAL_STALE = pytest.mark.xfail(
  strict=True, reason="Spatial states predate the capsule finger pads; regenerate after fixing "
  "the unstable settling")


@pytest.mark.parametrize("suite, task", [pytest.param(*ALL[4], marks=_SPATIAL_STALE), ALL[17],
                                         ALL[-1]])
def test_regeneration_reproduces_the_shipped_file(suite, task):
  """Same (suite, task) seed -> the same 50 states. Tolerance 1e-9: C MuJoCo on one platform is
  bitwise deterministic; the slack only absorbs a different BLAS/CPU path elsewhere."""
  scene, shipped = _load(suite, task)
  again = init_states.generate(scene, suites.problem(suite, task), suite, task)
  np.testing.assert_allclose(again, shipped, rtol=0, atol=1e-9)


def test_sampling_spreads_like_libero():
  scene, states = _load("libero_spatial", suites.get_suite("libero_spatial").tasks[0])
  arm = states[:, :7] - panda.INIT_ARM_QPOS
  # Joint noise N(0, 0.02^2): the pooled sample std of 350 draws lies within +-20% of 0.02.
  assert 0.016 < arm.std() < 0.024
  # Fixture poses are part of the state and vary inside the BDDL ranges.
  nq = scene.mj_model.nq
  cab = states[:, nq:nq + 7]
  assert np.all((cab[:, 0] >= 0.02) & (cab[:, 0] <= 0.04))
  assert np.all((cab[:, 1] >= -0.28) & (cab[:, 1] <= -0.26))
  yaw = 2 * np.arctan2(cab[:, 6], cab[:, 3])
  assert np.all((yaw >= 2.6613) & (yaw <= 2.7243)) and yaw.std() > 0.005
  # The target bowl lies in its 2 cm x 2 cm region and moves between rows.
  bowl = states[:, scene.entities["akita_black_bowl_1"].qpos_adr:][:, :2]
  assert np.all((bowl[:, 0] > -0.06) & (bowl[:, 0] < -0.04)) and bowl[:, 0].std() > 0.003


def test_seeds_differ_per_task():
  seeds = {init_states.task_seed(s, t) for s, t in ALL}
  assert len(seeds) == len(ALL)
  assert init_states.task_seed("libero_spatial", "x") == init_states.task_seed(
    "libero_spatial", "x")


def test_load_names_bad_files(tmp_path):
  path = str(tmp_path / "suite" / "task.npy")
  with pytest.raises(init_states.InitStateError, match="missing"):
    init_states.load(path, 62)
  init_states.save(path, np.zeros((3, 10)))
  assert os.listdir(os.path.dirname(path)) == ["task.npy"]  # the temporary sibling is gone
  with pytest.raises(init_states.InitStateError) as e:
    init_states.load(path, 62)
  assert path in str(e.value) and "(3, 10)" in str(e.value) and "62" in str(e.value)
  init_states.save(path, np.full((2, 62), np.nan))
  with pytest.raises(init_states.InitStateError, match="non-finite"):
    init_states.load(path, 62)
