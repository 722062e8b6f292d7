"""The colour-referring suite: what a video metric needs to know about each task.

  spec = referring_spec("REFERRING_SCENE2_pick_the_blue_block_and_place_it_in_the_wooden_box")
  spec["target"]["rgb"]        # (0.08, 0.22, 0.9): segment the target block by this colour
  [d["colour"] for d in spec["distractors"]]   # ["red", "yellow"]

The suite (`suites.SUITES["referring"]`, registered as `referring/<task>`) is the paper's
"pick the {red, blue, yellow} block and place it in the wooden box" probe of zero-shot spatial
referring (EC, RSR, ISR, TCR are scored on videos of it). `REFERRING_SCENE1_*` tasks have a red
and a blue block (in distribution); `REFERRING_SCENE2_*` add a yellow one (the appendix's
out-of-distribution test). Blocks are placed uniformly in one row in front of the box, so the
target's side varies between initial states; the box is a fixture behind them, towards the robot.
Success is `In(<target block>, wooden_box_1_contain_region)`. The objects are in
`mjx_envs.objects.blocks`, where the colour choice is explained.

`referring_spec(task)` is plain data (str, int, bool, float, lists, dicts: `json.dumps` takes it).
Colours are rgb in [0, 1] as the model stores them (`rgb`) and the same rounded to 8 bits
(`rgb8`); rendered pixels are these times a shading factor (`mjx_envs.render.renderer`).
"""

from __future__ import annotations

from typing import Any

import mujoco

from mjx_envs import arena, collision
from mjx_envs.bddl import language_from_filename
from mjx_envs.objects import blocks
from mjx_envs.robot import panda
from mjx_envs.tasks import suites

SUITE = "referring"
BOX = "wooden_box_1"
BOX_REGION = "wooden_box_1_contain_region"
_BLOCK_SUFFIX = "_block"


def _colour(rgba) -> dict[str, Any]:
  rgb = [round(float(c), 6) for c in rgba[:3]]
  return {"rgb": rgb, "rgb8": [int(round(255 * c)) for c in rgb]}


def _geom_names(scene, entity: str) -> list[str]:
  m = scene.mj_model
  ids = scene.entities[entity].geom_ids
  return [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in ids]


def _block(scene, name: str) -> dict[str, Any]:
  type_name = scene.entities[name].type_name
  colour = type_name[: -len(_BLOCK_SUFFIX)]
  return {"colour": colour, "object": name, "body": name, "geoms": _geom_names(scene, name),
          **_colour(blocks.BLOCK_RGBA[colour])}


def _body_names(m: mujoco.MjModel) -> list[str]:
  return [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in range(m.nbody)]


def robot_bodies(m: mujoco.MjModel) -> list[str]:
  """Names of the Panda's bodies (arm, hand, fingers) in a compiled scene."""
  return [b for b in _body_names(m) if b.startswith(("robot0_", "gripper0_"))]


def rendered_colours(m: mujoco.MjModel, only=None, exclude=()) -> list[list[float]]:
  """Distinct rgb of the geoms the renderer draws (groups 0-2, alpha > 0), sorted.

  Args:
    m: a compiled scene.
    only: body names whose geoms count (None: every body).
    exclude: body names whose geoms are left out (e.g. the blocks).

  Returns:
    [[r, g, b], ...] in [0, 1].
  """
  names = _body_names(m)
  keep = lambda b: (only is None or b in only) and b not in exclude  # noqa: E731
  out = {tuple(round(float(c), 6) for c in m.geom_rgba[g][:3]) for g in range(m.ngeom)
         if m.geom_group[g] < collision.GROUP_COLLISION_ONLY and m.geom_rgba[g][3] > 0
         and keep(names[int(m.geom_bodyid[g])])}
  return [list(c) for c in sorted(out)]


def referring_spec(task: str) -> dict[str, Any]:
  """The machine-readable description of one referring task, for colour-segmentation metrics.

  Args:
    task: a task name of the suite, with or without the `referring/` prefix.

  Returns:
    A dict with
      suite, task, language (LIBERO-style, from the file name), instruction (the BDDL one),
      max_episode_steps, n_blocks, out_of_distribution (True for the three-block scene);
      target: {colour, object, body, geoms, rgb, rgb8} of the block to move;
      distractors: the same for every other block, in BDDL order;
      box: {object, body, geoms, region (the `In` site), rgb, rgb8, inner_half_size, height};
      gripper_rgb: distinct rgb of the hand and fingers; robot_rgb: of every robot geom;
      table_rgb, floor_rgb: the arena's colours;
      background_rgb: distinct rgb of every rendered geom that is not a block (box, table, legs,
        floor, robot): what a block's colour must not be confused with.

  Raises:
    KeyError: not a task of the suite (the message lists them).
  """
  name = task.split("/", 1)[1] if task.startswith(f"{SUITE}/") else task
  problem = suites.problem(SUITE, name)
  scene = suites.scene(SUITE, name)
  goal = problem.goal[0]
  target = goal.args[0]
  block_names = [o for o in problem.object_names
                 if scene.entities[o].type_name.endswith(_BLOCK_SUFFIX)]
  m = scene.mj_model
  gripper_bodies = (panda.HAND_BODY,) + panda.FINGER_BODIES
  return {
    "suite": SUITE,
    "task": name,
    "language": language_from_filename(name),
    "instruction": problem.language,
    "max_episode_steps": suites.get_suite(SUITE).max_episode_steps,
    "n_blocks": len(block_names),
    "out_of_distribution": len(block_names) > 2,
    "target": _block(scene, target),
    "distractors": [_block(scene, b) for b in block_names if b != target],
    "box": {"object": BOX, "body": BOX, "geoms": _geom_names(scene, BOX), "region": goal.args[1],
            "inner_half_size": blocks.BOX_INNER_HALF, "height": blocks.BOX_HEIGHT,
            **_colour(blocks.WOOD_RGBA)},
    "gripper_rgb": rendered_colours(m, only=gripper_bodies),
    "robot_rgb": rendered_colours(m, only=robot_bodies(m)),
    "table_rgb": _colour(arena.TABLE_RGBA)["rgb"],
    "floor_rgb": _colour(arena.FLOOR_RGBA)["rgb"],
    "background_rgb": rendered_colours(m, exclude=block_names),
  }


def tasks() -> tuple[str, ...]:
  """The suite's task names, two-block scene first."""
  return suites.get_suite(SUITE).tasks


__all__ = ["BOX", "BOX_REGION", "SUITE", "referring_spec", "rendered_colours", "robot_bodies",
           "tasks"]
