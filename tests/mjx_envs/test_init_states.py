"""Shipped initial states: deterministic, at rest, non-overlapping, inside their regions."""

import dataclasses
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


@pytest.mark.parametrize("suite, task", [ALL[4], ALL[5], ALL[11], ALL[13]])
def test_states_start_at_rest(suite, task):
  """0.5 s of the env's physics (robot held, as a controller would hold it) moves no object by
  1 mm. Tasks: the bowl in the open drawer, the bowls stacked on the ramekin and the cookie box,
  the milk carton standing next to the cream cheese (the cases that were ejected while settling
  with the env's 8-iteration cap), and one more Object scene."""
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


# Known open item: the generator now settles with a converged solver (`init_states`, stacks and tall
# cartons were ejected with the env's 8-iteration cap), so it no longer reproduces the shipped
# LIBERO-Spatial states (which also predate the capsule finger pads: 1.3e-5 everywhere) nor 7 of the
# 10 LIBERO-Object files (other rejections, so other rows; tasks 0, 3, 5 are reproduced). The
# shipped files are kept: on the regenerated states the scripted expert did worse on every sample
# measured (CPU, 2026-12-12:
# Spatial tasks 4 and 5 14/16 each vs 16/16 on the shipped states, the expert test's 8 Spatial
# worlds 6/8 vs 8/8, Object task 9 states 0-3 1/4). Strict xfail: this fails loudly once the files
# are regenerated (`python -m mjx_envs.tasks.make_init_states --suite ...`) after a 50-state
# expert sweep has shown the regenerated states are as good.
_STALE = pytest.mark.xfail(strict=True, reason="shipped states kept until a 50-state expert sweep "
                           "validates the regenerated ones")
SPATIAL = [(s, t) for s, t in ALL if s == "libero_spatial"]
# Default: the two Spatial tasks whose settling used to eject stacks (the bowl in the open top
# drawer / on the ramekin), one reproduced and one stale Object task, one Goal task; the other
# eight Spatial tasks are slow-marked (~10 s each on the shared CPU).
GOAL_STOVE = ("libero_goal", "put_the_bowl_on_the_stove")
_REGEN = ([pytest.param(*ALL[4], marks=_STALE), pytest.param(*ALL[5], marks=_STALE), ALL[10],
           pytest.param(*ALL[17], marks=_STALE), GOAL_STOVE, ALL[-1]]
          + [pytest.param(*st, marks=[pytest.mark.slow, _STALE]) for st in SPATIAL
             if st not in ALL[4:6]])


@pytest.mark.parametrize("suite, task", _REGEN)
def test_regeneration_reproduces_the_shipped_file(suite, task):
  """Same (suite, task) seed -> the same 50 states. Tolerance 1e-9: C MuJoCo on one platform is
  bitwise deterministic; the slack only absorbs a different BLAS/CPU path elsewhere."""
  scene, shipped = _load(suite, task)
  again = init_states.generate(scene, suites.problem(suite, task), suite, task)
  np.testing.assert_allclose(again, shipped, rtol=0, atol=1e-9)


def test_settling_keeps_stacks_and_leaves_the_env_model_alone():
  """The bowls stacked on the ramekin and the cookie box settle without being ejected.

  With the env's 8-iteration Newton cap, 19 of the first 30 laid-out samples of this task flew
  apart while settling (the bowl sinking into the box until the contact blew up); with the
  settling cap of `init_states.SETTLE_ITERATIONS` none did. One rejection in ten is tolerated so
  that a rare legitimate one (a bowl sliding off its support) does not fail the test.
  """
  suite, task = ALL[5]
  scene = suites.scene(suite, task)
  sampler = init_states.Sampler(scene, suites.problem(suite, task))
  assert scene.mj_model.opt.iterations == 8  # the env's physics, untouched by the sampler
  assert sampler.m.opt.iterations == init_states.SETTLE_ITERATIONS
  rng = np.random.default_rng(init_states.task_seed(suite, task))
  settled = rejected = 0
  while settled < 10:
    if sampler._sample_once(rng):  # pylint: disable=protected-access
      if sampler._settle():  # pylint: disable=protected-access
        settled += 1
      else:
        rejected += 1
  assert rejected <= 1, rejected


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


def test_only_objects_with_a_yaw_range_are_turned():
  """The sampler draws a yaw only for objects with `ObjectModel.yaw_range` (LIBERO-10's mugs, moka
  pot and book). No object of the other suites has one, so their sampling draws exactly what it
  did before yaws existed: the reproduced files above (Object, Goal, referring) show that."""
  turned = {"porcelain_mug", "white_yellow_mug", "red_coffee_mug", "moka_pot", "black_book"}
  for suite, task in ALL:
    scene = suites.scene(suite, task)
    for name in scene.object_names:
      model = scene.object_models[name]
      assert (model.yaw_range is not None) == (model.type_name in turned), (suite, name)
      assert suite == "libero_10" or model.yaw_range is None, (suite, name)
  book = suites.scene("libero_10", suites.get_suite("libero_10").tasks[5]).object_models[
    "black_book_1"]
  # The world-axis footprint of a turned object: a quarter turn swaps x and y, 45 degrees
  # covers both; yaw 0 is the object-frame box itself.
  hx, hy = book.footprint()
  np.testing.assert_allclose(book.footprint(np.pi / 2), (hy, hx), atol=1e-12)
  np.testing.assert_allclose(book.footprint(np.pi / 4), ((hx + hy) / np.sqrt(2),) * 2, atol=1e-12)
  with pytest.raises(ValueError, match="yaw_range"):
    dataclasses.replace(book, yaw_range=(1.0, 0.0))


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
