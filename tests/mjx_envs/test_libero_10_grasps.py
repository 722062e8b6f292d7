"""Grasps for LIBERO-10's new objects, proven with `mjx_envs.experts.ScriptedExpert`.

Each task is a single-goal BDDL file in LIBERO's syntax, made from a shipped LIBERO-10 file by
replacing its goal (and, for the book, adding one table region): the scene, its objects and their
LIBERO-like initial placement stay those of the suite. Each gets its own small init-state file
(sampled by `init_states.generate` with the suite's rules) and is registered as a one-task suite
for the test's duration, so `LiberoTaskEnv` and the expert see it like a shipped task.

Compile budget (2-core CPU): every task has its own jitted rollout (about a minute to compile,
then 1-2 minutes of B=4 episodes), so the rollouts are slow-marked and, to keep CI's total time
in budget, only the book in the slot runs here (it covers the upright, yaw-sampled book and the
caddy's lowered regions); the other entries of `TASKS` are run by hand
(`_run` on `_OneTaskSuite`); the static grasp checks are not slow.
Measured with seed 0 on the 4 states each (C MuJoCo-sampled, MJX rollouts): every entry of `TASKS`
4/4, in 73-133 steps. The book goes into the back slot only with the caddy turned to face it
(`_caddy_facing_the_book`); with the suite's caddy pose it was 0/4 (the book ends on the walls or
in the wrong compartment), because the expert cannot turn the book in the hand; LIBERO-10 task 5
itself is served by `mjx_envs.experts.reorient.slot_place_skill`, which turns it
(`test_libero_10_experts.py`).
"""

import math
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_envs import experts, rollout
from mjx_envs.experts import grasps
from mjx_envs.objects import make_object
from mjx_envs.tasks import init_states, suites
from mjx_envs.tasks.libero_env import LiberoTaskEnv

L10 = "libero_10"
KITCHEN3 = "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it"
LIVING5 = ("LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_"
           "mug_on_the_right_plate")
STUDY1 = "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy"
N_STATES = 4
EPISODE_STEPS = 300  # one pick and place; LIBERO-10 allows 520 for two


def _single_goal_bddl(shipped_task: str, goal: str, extra_regions: str = "") -> str:
  """The shipped file's text with `(:goal ...)` replaced and regions appended (LIBERO syntax)."""
  with open(suites.bddl_path(L10, shipped_task)) as f:
    text = f.read()
  text, n = re.subn(r"\(:goal .*\)\)\s*$", f"(:goal (And {goal})))\n", text, flags=re.S)
  assert n == 1, shipped_task
  if extra_regions:
    text = text.replace("  (:regions\n", "  (:regions\n" + extra_regions, 1)
  return text


class _OneTaskSuite:
  """Registers a BDDL text as suite `<name>` with one task, files under `root` (monkeypatched)."""

  def __init__(self, mp, root, name, text, edit_rows=None):
    self.suite, self.task = name, name.upper()
    os.makedirs(os.path.join(root, name), exist_ok=True)
    bddl = os.path.join(root, name, f"{self.task}.bddl")
    with open(bddl, "w") as f:
      f.write(text)
    bddl_path, path_for = suites.bddl_path, init_states.path_for
    mp.setitem(suites.SUITES, name, suites.Suite(name, (self.task,), EPISODE_STEPS))
    mp.setattr(suites, "bddl_path", lambda s, t: bddl if s == name else bddl_path(s, t))
    mp.setattr(init_states, "path_for", lambda s, t, root_=init_states.INIT_DIR: (
      os.path.join(root, name, f"{self.task}.npy") if s == name else path_for(s, t, root_)))
    scene = suites.scene(name, self.task)
    states = init_states.generate(scene, suites.problem(name, self.task), name, self.task,
                                  N_STATES)
    if edit_rows is not None:
      states = edit_rows(scene, states)
    init_states.save(init_states.path_for(name, self.task), states)
    self.env = LiberoTaskEnv(name, self.task, render_cameras=())


def _caddy_facing_the_book(scene, states):
  """Rows with the caddy turned (about its origin) so its back slot runs along the book's width.

  The scripted expert keeps the hand's yaw from grasp to release, and the book stands at a yaw in
  [-135, -90] degrees (LIBERO's); a slot at the suite's caddy yaw (pi) would need the book turned
  by 45-90 degrees in the hand. Turning the fixture instead isolates grasp, carry and insertion.
  """
  states = states.copy()
  nq = scene.mj_model.nq
  a = scene.entities["black_book_1"].qpos_adr
  w, z = states[:, a + 3], states[:, a + 6]
  yaw = 2 * np.arctan2(z, w) + math.pi  # the slot's walls face +-x of the caddy, as the book's
  o = nq + 7 * scene.fixture_names.index("desk_caddy_1")
  states[:, o + 3:o + 7] = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1)
  return states


# name -> (shipped file, goal, extra regions, row edit)
TASKS = {
  "moka_on_stove": (KITCHEN3, "(On moka_pot_1 flat_stove_1_cook_region)", "", None),
  "white_mug_on_plate": (LIVING5, "(On porcelain_mug_1 plate_1)", "", None),
  "yellow_mug_on_plate": (LIVING5, "(On white_yellow_mug_1 plate_2)", "", None),
  "book_in_back_slot": (STUDY1, "(In black_book_1 desk_caddy_1_back_contain_region)", "",
                        _caddy_facing_the_book),
  # A free table spot between the book and the caddy (relative to the study table's offset).
  "book_to_the_front": (STUDY1, "(On black_book_1 study_table_book_goal_region)",
                        "    (book_goal_region\n      (:target study_table)\n"
                        "      (:ranges ((-0.1 0.0 0.0 0.08))))\n", None),
}


def _run(env, seed=0):
  expert = experts.make_expert(env)
  fn = rollout.make_rollout(env, expert, max_steps=env.config.episode_length)
  rows = env.init_states
  result = fn(jnp.asarray(rows, jnp.float32), jnp.arange(rows.shape[0], dtype=jnp.int32),
              jax.random.PRNGKey(seed))
  return np.asarray(result.success), np.asarray(result.steps)


# ---- static grasp geometry ---------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["porcelain_mug", "white_yellow_mug", "red_coffee_mug"])
def test_mug_rim_grasps_keep_clear_of_the_handle(kind):
  """Three rim candidates, all at least 90 degrees from the handle (on +x, render-only): none puts
  the outer pad through it. The bowl, without protrusions, keeps all four of its walls."""
  gs = grasps.grasp_set(make_object(kind, f"{kind}_1"))
  assert gs.kind == "rim" and gs.outer_only and len(gs.points) == 3
  gaps = np.abs((gs.axes + np.pi) % (2 * np.pi) - np.pi)  # angle from +x, the handle
  assert gaps.min() > np.radians(89.0), np.degrees(gs.axes)
  # Grip site 1.6 cm below the rim (0.5 mm: the hidden grip box on the flared wall reaches 0.1 mm
  # above the rendered rim), on the wall (radius 3.7-3.8 cm), pinching the 8 mm grip box.
  top = make_object(kind, f"{kind}_1").top_z
  np.testing.assert_allclose(gs.points[:, 2], top - grasps.RIM_BELOW_TOP, atol=5e-4)
  np.testing.assert_allclose(np.hypot(gs.points[:, 0], gs.points[:, 1]), 0.0375, atol=1.5e-3)
  assert len(grasps.grasp_set(make_object("akita_black_bowl", "b")).points) == 4


def test_upright_book_is_pinched_across_its_thickness_above_the_caddy_walls():
  """One candidate: fingers along the book's 2.9 cm thickness (its 11 cm width is beyond the
  gripper), palm above its top edge, and pads high enough that with the book standing on the
  caddy's floor they stay above the slot's walls (the pads are wider than the slot's clearance)."""
  from mjx_envs.objects import study  # pylint: disable=import-outside-toplevel

  book = make_object("black_book", "black_book_1")
  gs = grasps.grasp_set(book)
  assert gs.kind == "box" and len(gs.points) == 1
  assert abs(gs.axes[0]) < 1e-6  # along the object's x: the thickness
  np.testing.assert_allclose(gs.half_widths, [study.BOOK_HALF[0]], atol=1e-6)
  z = float(gs.points[0, 2])
  assert z + grasps.PALM_ABOVE_SITE > book.top_z  # the palm clears the top edge
  pad_bottom_in_slot = study.CADDY_FLOOR + z - grasps.PAD_HALF_HEIGHT
  assert pad_bottom_in_slot > study.CADDY_WALL_HEIGHT, pad_bottom_in_slot


def test_moka_pot_is_pinched_across_its_upper_chamber():
  pot = make_object("moka_pot", "moka_pot_1")
  gs = grasps.grasp_set(pot)
  assert gs.kind == "box" and len(gs.points) == 2  # both horizontal axes of the 5.4 cm chamber
  from mjx_envs.objects import kitchenware  # pylint: disable=import-outside-toplevel

  np.testing.assert_allclose(gs.half_widths, [kitchenware.MOKA_UPPER_HALF[0]] * 2, atol=1e-6)
  # Pads on the collector (above the waist), palm above the lid.
  assert gs.points[0, 2] - grasps.PAD_HALF_HEIGHT > kitchenware.MOKA_WAIST
  assert gs.points[0, 2] + grasps.PALM_ABOVE_SITE > pot.top_z


# ---- the scripted expert on single-goal tasks ----------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("name", ["book_in_back_slot"])
def test_scripted_expert_moves_the_new_objects(name, tmp_path):
  """Four initial states each. Outcomes are deterministic for a fixed seed on one platform, but
  MJX's float32 contacts make single episodes platform-dependent, so one failure in four is
  tolerated (as in `test_experts`); measured here: 4/4 on each."""
  shipped, goal, extra, edit = TASKS[name]
  with pytest.MonkeyPatch.context() as mp:
    env = _OneTaskSuite(mp, str(tmp_path), name, _single_goal_bddl(shipped, goal, extra),
                        edit).env
    success, steps = _run(env)
  assert success.sum() >= N_STATES - 1, (name, success, steps)
  # A pick and place takes well over 40 steps; success ends the episode before the limit.
  assert np.all((steps[success] > 40) & (steps[success] < EPISODE_STEPS)), steps
