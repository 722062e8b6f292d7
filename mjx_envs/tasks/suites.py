"""The shipped suites: task order, step limits, file locations, parsed problems and scenes.

Task order is LIBERO's benchmark order (`libero_suite_task_map.py`, libero.md section 1); task names
are LIBERO's BDDL file names without `.bddl`.
"""

from __future__ import annotations

import dataclasses
import functools
import os

from mjx_envs.bddl import ProblemSpec, parse_bddl_file
from mjx_envs.tasks.scene import Scene, cached_scene

BDDL_DIR = os.path.join(os.path.dirname(__file__), "bddl_files")


@dataclasses.dataclass(frozen=True)
class Suite:
  """A task suite.

  Attributes:
    name: e.g. `libero_spatial`.
    tasks: task names in benchmark order.
    max_episode_steps: policy steps allowed per episode (OpenVLA's limits; libero.md 6.2).
  """

  name: str
  tasks: tuple[str, ...]
  max_episode_steps: int


def _spatial(stem: str) -> str:
  return f"pick_up_the_black_bowl_{stem}_and_place_it_on_the_plate"


def _object(item: str) -> str:
  return f"pick_up_the_{item}_and_place_it_in_the_basket"


def _referring(scene: str, colour: str) -> str:
  return f"{scene}_pick_the_{colour}_block_and_place_it_in_the_wooden_box"


SUITES: dict[str, Suite] = {
  "libero_spatial": Suite("libero_spatial", tuple(_spatial(s) for s in (
    "between_the_plate_and_the_ramekin",
    "next_to_the_ramekin",
    "from_table_center",
    "on_the_cookie_box",
    "in_the_top_drawer_of_the_wooden_cabinet",
    "on_the_ramekin",
    "next_to_the_cookie_box",
    "on_the_stove",
    "next_to_the_plate",
    "on_the_wooden_cabinet",
  )), 220),
  "libero_object": Suite("libero_object", tuple(_object(s) for s in (
    "alphabet_soup",
    "cream_cheese",
    "salad_dressing",
    "bbq_sauce",
    "ketchup",
    "tomato_sauce",
    "butter",
    "milk",
    "chocolate_pudding",
    "orange_juice",
  )), 280),
  # One kitchen layout, ten goals (libero.md section 1.3); all ten share one compiled model.
  "libero_goal": Suite("libero_goal", (
    "open_the_middle_drawer_of_the_cabinet",
    "put_the_bowl_on_the_stove",
    "put_the_wine_bottle_on_top_of_the_cabinet",
    "open_the_top_drawer_and_put_the_bowl_inside",
    "put_the_bowl_on_top_of_the_cabinet",
    "push_the_plate_to_the_front_of_the_stove",
    "put_the_cream_cheese_in_the_bowl",
    "turn_on_the_stove",
    "put_the_bowl_on_the_plate",
    "put_the_wine_bottle_on_the_rack",
  ), 300),
  # LIBERO-Long: ten two-step tasks over living-room, kitchen and study scenes (libero.md 1.4);
  # task names keep LIBERO's `<SCENE>_` prefix. Tasks of one scene share a compiled model. The
  # study file keeps LIBERO's table-relative ranges; `scene.world_ranges` adds the study table's
  # (-0.2, 0) workspace offset.
  "libero_10": Suite("libero_10", (
    "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket",
    "LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket",
    "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it",
    "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it",
    "LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_"
    "the_right_plate",
    "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy",
    "LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_"
    "right_of_the_plate",
    "LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket",
    "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove",
    "KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it",
  ), 520),
  # Colour referring (paper: "Zero-shot Spatial Referring Abilities"; `mjx_envs.tasks.referring`):
  # SCENE1 has a red and a blue block, SCENE2 (out of distribution) adds a yellow one. Not LIBERO.
  "referring": Suite("referring", tuple(_referring(scene, c) for scene, colours in (
    ("REFERRING_SCENE1", ("red", "blue")),
    ("REFERRING_SCENE2", ("red", "blue", "yellow")),
  ) for c in colours), 220),
}


def bddl_path(suite: str, task: str) -> str:
  return os.path.join(BDDL_DIR, suite, f"{task}.bddl")


def get_suite(suite: str) -> Suite:
  if suite not in SUITES:
    raise KeyError(f"unknown suite {suite!r}; shipped suites: {sorted(SUITES)}")
  return SUITES[suite]


@functools.lru_cache(maxsize=None)
def problems(suite: str) -> tuple[ProblemSpec, ...]:
  """Parsed problems of a suite, in task order."""
  return tuple(parse_bddl_file(bddl_path(suite, t)) for t in get_suite(suite).tasks)


def problem(suite: str, task: str) -> ProblemSpec:
  s = get_suite(suite)
  if task not in s.tasks:
    raise KeyError(f"unknown task {task!r} in {suite}; tasks: {list(s.tasks)}")
  return problems(suite)[s.tasks.index(task)]


def scene(suite: str, task: str) -> Scene:
  """The compiled scene of a task; tasks with the same structure share one (cached) scene.

  The whole suite's problems are passed as siblings, so the shared model keeps the contacts every
  task needs and does not depend on which task is built first.
  """
  return cached_scene(problem(suite, task), problems(suite))
