"""LIBERO-Spatial objects and fixtures as primitive compounds.

Sizes follow LIBERO's collision boxes (assets under `stable_scanned_objects/`,
`stable_hope_objects/` and `articulated_objects/`, with their XML scale applied); masses are
LIBERO's observed values (plate 0.030 kg, akita bowl 0.058 kg; libero.md section 4); the HOPE
cookie box gets density 100 with the 0.1 kg floor of `mjx_envs.objects.groceries`. Origins follow
LIBERO: scanned objects (bowl, plate, ramekin) and fixtures have their origin at the bottom,
HOPE objects (the cookie box) at their centre.

Collision shapes are kept small on purpose (MJX allocates contact slots per geom pair): a bowl is a
square foot plus eight render-only walls with four hidden capsules in the "grip" layer (the rim a
gripper pinches); the plate and the ramekin collide as one box under a rendered cylinder.
"""

from __future__ import annotations

import math

from mjx_envs.objects.base import (
  HOPE_DENSITY,
  HOPE_MIN_MASS,
  Articulation,
  Geom,
  ObjectModel,
  Site,
  box,
  ring_walls,
  yaw_quat,
)

BLACK_GLAZE = (0.09, 0.09, 0.1, 1.0)
PORCELAIN = (0.93, 0.92, 0.88, 1.0)
CREAM = (0.95, 0.91, 0.82, 1.0)
DARK_WOOD = (0.36, 0.22, 0.12, 1.0)
MID_WOOD = (0.45, 0.29, 0.16, 1.0)
METAL = (0.62, 0.62, 0.64, 1.0)
DARK_METAL = (0.22, 0.22, 0.24, 1.0)
BURNER = (0.07, 0.07, 0.07, 1.0)


def akita_black_bowl(name: str) -> ObjectModel:
  """Black bowl: 0.096 m across, 0.053 m tall, 0.058 kg (LIBERO mesh scaled 0.7)."""
  height = 0.053
  # The side flares from 0.036 m at the foot to 0.046 m at the rim, like the scanned bowl, so a
  # neighbouring plate's rim does not meet the wall.
  walls = ring_walls(8, 0.036, 0.046, 0.005, height, 0.006, BLACK_GLAZE)
  geoms = (
    box((0.03, 0.03, 0.003), (0, 0, 0.003), BLACK_GLAZE),
    # Render-only second foot, turned 45 degrees, so the floor looks round from above.
    box((0.03, 0.03, 0.0025), (0, 0, 0.0035), BLACK_GLAZE, collide=False,
        quat=yaw_quat(math.pi / 4)),
  ) + walls
  return ObjectModel("akita_black_bowl", name, movable=True, geoms=geoms, mass=0.058,
                     radius=0.04, bottom_z=0.0, top_z=height)


def plate(name: str) -> ObjectModel:
  """White plate: 0.12 m across, 0.01 m thick, 0.030 kg."""
  geoms = (
    Geom("cylinder", (0.06, 0.005), (0, 0, 0.005), PORCELAIN, collide=False),
    # Collision proxy: a square inside the rim; a bowl placed within LIBERO's 3 cm success radius
    # always rests on it.
    box((0.045, 0.045, 0.005), (0, 0, 0.005), PORCELAIN, visible=False),
  )
  return ObjectModel("plate", name, movable=True, geoms=geoms, mass=0.030,
                     radius=0.06, bottom_z=0.0, top_z=0.01)


def glazed_rim_porcelain_ramekin(name: str) -> ObjectModel:
  """Ramekin: 0.08 m across, 0.043 m tall; collides as a solid block so a bowl can rest on it."""
  h = 0.0425
  geoms = (
    Geom("cylinder", (0.04, h / 2), (0, 0, h / 2), CREAM, collide=False),
    Geom("cylinder", (0.034, 0.0008), (0, 0, h + 0.0008), (0.8, 0.76, 0.68, 1.0), collide=False),
    box((0.035, 0.035, h / 2), (0, 0, h / 2), CREAM, visible=False),
  )
  return ObjectModel("glazed_rim_porcelain_ramekin", name, movable=True, geoms=geoms, mass=0.05,
                     radius=0.04, bottom_z=0.0, top_z=h)


def cookies(name: str) -> ObjectModel:
  """Cookie box lying flat: 0.062 x 0.083 x 0.019 m; 0.1 kg (the HOPE mass floor)."""
  half = (0.031, 0.0415, 0.0094)
  geoms = (
    box(half, (0, 0, 0), (0.82, 0.42, 0.16, 1.0)),
    # A printed band on top so the box reads as packaging, not a block.
    box((0.022, 0.03, 0.0004), (0, 0, half[2] + 0.0004), (0.95, 0.85, 0.6, 1.0), collide=False),
  )
  mass = max(HOPE_DENSITY * 8 * half[0] * half[1] * half[2], HOPE_MIN_MASS)  # as the groceries
  return ObjectModel("cookies", name, movable=True, geoms=geoms, mass=mass,
                     radius=math.hypot(half[0], half[1]), bottom_z=-half[2], top_z=half[2])


# Cabinet layout (fixture frame: drawers open towards -y, origin at the bottom centre). The shell is
# one box; the three drawers are slide-jointed bodies as in LIBERO (range [-0.16, 0.01],
# damping 50).
_SHELL_HALF = (0.125, 0.095, 0.111)
_SHELL_POS = (0.004, 0.016, 0.111)
_FRONT_Y = _SHELL_POS[1] - _SHELL_HALF[1]  # -0.079: the shell's front face
_DRAWER_Z = {"top": 0.1835, "middle": 0.114, "bottom": 0.045}  # drawer-front centres
_REGION_Z = {"top": 0.18563, "middle": 0.1169, "bottom": 0.04701}  # LIBERO's region sites


def _drawer(level: str, tray: bool) -> Articulation:
  z = _DRAWER_Z[level]
  front = (
    box((0.112, 0.003, 0.031), (0.004, _FRONT_Y - 0.003, z), MID_WOOD),
    box((0.045, 0.006, 0.006), (0.004, _FRONT_Y - 0.012, z), METAL, collide=False),
  )
  geoms = front
  if tray:
    # An open-top tray behind the front so an object can sit in the open drawer. Only its bottom
    # collides; the side and back walls render (nothing in these suites pushes against them).
    depth = 0.08
    yc = _FRONT_Y + depth
    bottom_z = z - 0.0285
    geoms = front + (
      box((0.107, depth, 0.004), (0.004, yc, bottom_z), MID_WOOD),
      box((0.003, depth, 0.026), (0.004 - 0.104, yc, bottom_z + 0.026), MID_WOOD, collide=False),
      box((0.003, depth, 0.026), (0.004 + 0.104, yc, bottom_z + 0.026), MID_WOOD, collide=False),
      box((0.107, 0.003, 0.026), (0.004, yc + depth, bottom_z + 0.026), MID_WOOD, collide=False),
    )
  site = Site(f"{level}_region", (0.00328, 0.01128, _REGION_Z[level]), (0.10224, 0.07561, 0.02993))
  return Articulation(f"{level}_drawer", f"{level}_level", "slide", (0.0, 1.0, 0.0), (-0.16, 0.01),
                      50.0, geoms, (site,))


def wooden_cabinet(name: str) -> ObjectModel:
  """Three-drawer cabinet, 0.25 x 0.19 x 0.22 m, sites top_side and top/middle/bottom_region.

  Only the top drawer has a tray (LIBERO-Spatial puts a bowl in it); the middle and bottom drawers
  are fronts on their slide joints, which keeps the qpos layout (3 drawer joints) of LIBERO.
  """
  geoms = (box(_SHELL_HALF, _SHELL_POS, DARK_WOOD),)
  sites = (Site("top_side", (0.00354, 0.01567, 0.22152), (0.12534, 0.09438, 0.00147)),)
  arts = (_drawer("top", tray=True), _drawer("middle", tray=False), _drawer("bottom", tray=False))
  return ObjectModel("wooden_cabinet", name, movable=False, geoms=geoms, sites=sites,
                     articulations=arts, bottom_z=0.0,
                     top_z=2 * _SHELL_HALF[2])


def flat_stove(name: str) -> ObjectModel:
  """Flat stove: a 0.19 m square burner block beside a knob on a hinge (range [-0.005, 2.1])."""
  bx = 0.15  # burner centre along +x from the knob, as in LIBERO
  geoms = (
    box((0.095, 0.095, 0.02), (bx, 0, 0.02), DARK_METAL),
    Geom("cylinder", (0.07, 0.0015), (bx, 0, 0.0415), BURNER, collide=False),
    Geom("cylinder", (0.035, 0.004), (0.0, 0, 0.004), DARK_METAL, collide=False),
  )
  knob = Articulation(
    "knob", "knob_joint", "hinge", (0.0, 0.0, 1.0), (-0.005, 2.1), 1.0,
    geoms=(
      Geom("cylinder", (0.02, 0.012), (0, 0, 0.02), (0.1, 0.1, 0.1, 1.0), collide=False),
      box((0.006, 0.022, 0.012), (0, 0, 0.02), (0.1, 0.1, 0.1, 1.0), visible=False),
    ))
  sites = (Site("cook_region", (bx, 0, 0.02), (0.075, 0.075, 0.0025)),)
  return ObjectModel("flat_stove", name, movable=False, geoms=geoms, sites=sites,
                     articulations=(knob,), bottom_z=0.0, top_z=0.04)
