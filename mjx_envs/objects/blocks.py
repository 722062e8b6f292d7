"""Coloured blocks and the wooden box of the referring suite (`mjx_envs.tasks.referring`).

The paper scores world models on "pick the {red, blue, yellow} block and place it in the wooden
box" (Zero-shot Spatial Referring Abilities): the metrics (EC, RSR, ISR, TCR) are computed from
generated videos by segmenting the blocks and the gripper by colour. So each block is a single
box geom of one saturated colour, and the hues are chosen to be far from everything else the
agentview sees (the tan table, the grey floor, the white and dark-grey robot, the wooden box):

  colour   rgb                 hue [deg]   nearest other hue in the scene
  red      (0.86, 0.06, 0.10)  357         box wood 27, table 30
  yellow   (0.92, 0.88, 0.06)   57         table 30, box wood 27
  blue     (0.08, 0.22, 0.90)  230         the renderer's sky 210 (saturation 0.28)

Red leans a little towards magenta, away from the wood and table hues, and yellow is near pure
yellow (60); the blocks' saturation is >= 0.9 against the table's 0.43, and the robot and floor are
grey (saturation < 0.1). The renderer scales a geom's rgb by one shading
factor, which keeps hue and saturation (until a channel clips at 1).

Sizes: a 4.5 cm cube (the Panda's pads open to ~7.8 cm; the scripted expert pinches boxes up to
6.8 cm across). The box is a fixture (a mocap body, so the gripper cannot shove it), an open-top
tray of a bottom plate and four walls whose interior (15 x 15 cm, 5 cm deep) leaves room for the
open pads (+-4.7 cm about the block) while the block is let go, with LIBERO's `contain_region`
site naming its inside for `In`.
"""

from __future__ import annotations

import math

from mjx_envs.objects.base import HOPE_MIN_MASS, ObjectModel, Site, box
from mjx_envs.objects.tabletop import MID_WOOD

# Block colours by BDDL colour word (rgba). `mjx_envs.tasks.referring.referring_spec` exports them.
BLOCK_RGBA: dict[str, tuple[float, float, float, float]] = {
  "red": (0.86, 0.06, 0.10, 1.0),
  "blue": (0.08, 0.22, 0.90, 1.0),
  "yellow": (0.92, 0.88, 0.06, 1.0),
}
BLOCK_HALF = 0.0225  # m: a 4.5 cm cube
# 0.1 kg rather than a wooden cube's ~0.055 kg: lighter objects were shot out of the 20 N finger
# servos' pinch under MJX (`mjx_envs.objects.groceries._mass`), and HOPE_MIN_MASS is the floor the
# groceries use for the same reason.
BLOCK_MASS = HOPE_MIN_MASS
WOOD_RGBA = MID_WOOD  # the drawer fronts' wood (`mjx_envs.objects.tabletop`)

# Wooden box layout (origin at the bottom centre) [m].
BOX_INNER_HALF = 0.075  # interior half-width, both axes
BOX_WALL = 0.008  # wall thickness
BOX_BOTTOM = 0.01  # bottom plate thickness
BOX_HEIGHT = 0.06  # top of the walls above the origin


def block(colour: str, name: str) -> ObjectModel:
  """A cube of one colour: one box geom, origin at its centre.

  Args:
    colour: a key of `BLOCK_RGBA`.
    name: the instance name, e.g. `red_block_1`.

  Raises:
    KeyError: an unknown colour (the message lists the known ones).
  """
  if colour not in BLOCK_RGBA:
    raise KeyError(f"unknown block colour {colour!r}; known: {sorted(BLOCK_RGBA)}")
  h = BLOCK_HALF
  return ObjectModel(f"{colour}_block", name, movable=True,
                     geoms=(box((h, h, h), (0, 0, 0), BLOCK_RGBA[colour]),), mass=BLOCK_MASS,
                     radius=math.hypot(h, h), bottom_z=-h, top_z=h)


def red_block(name: str) -> ObjectModel:
  return block("red", name)


def blue_block(name: str) -> ObjectModel:
  return block("blue", name)


def yellow_block(name: str) -> ObjectModel:
  return block("yellow", name)


def wooden_box(name: str) -> ObjectModel:
  """Open-top wooden box (fixture): 0.166 x 0.166 x 0.06 m outside, site `contain_region`.

  `contain_region` spans the interior above the bottom plate (half-size 0.07 x 0.07 x 0.025, up to
  the wall tops): a block resting inside has its centre 0.0325 m above the origin, well within it.
  """
  inner, t = BOX_INNER_HALF, BOX_WALL
  outer = inner + t
  wall_half_z = (BOX_HEIGHT - BOX_BOTTOM) / 2
  wall_z = BOX_BOTTOM + wall_half_z
  geoms = (
    box((outer, outer, BOX_BOTTOM / 2), (0, 0, BOX_BOTTOM / 2), WOOD_RGBA),
    box((t / 2, outer, wall_half_z), (inner + t / 2, 0, wall_z), WOOD_RGBA),
    box((t / 2, outer, wall_half_z), (-(inner + t / 2), 0, wall_z), WOOD_RGBA),
    box((inner, t / 2, wall_half_z), (0, inner + t / 2, wall_z), WOOD_RGBA),
    box((inner, t / 2, wall_half_z), (0, -(inner + t / 2), wall_z), WOOD_RGBA),
  )
  region_half_z = (BOX_HEIGHT - BOX_BOTTOM) / 2
  sites = (Site("contain_region", (0, 0, BOX_BOTTOM + region_half_z),
                (inner - 0.005, inner - 0.005, region_half_z)),)
  return ObjectModel("wooden_box", name, movable=False, geoms=geoms, sites=sites,
                     radius=math.hypot(outer, outer), bottom_z=0.0, top_z=BOX_HEIGHT)
