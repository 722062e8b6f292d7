"""LIBERO's articulated and static fixtures as primitive compounds: cabinet, stove, microwave, rack.

Sizes and poses are LIBERO's (`assets/articulated_objects/{wooden_cabinet,flat_stove,microwave}.xml`
and `turbosquid_objects/wine_rack/wine_rack.xml`, scales applied), joint ranges and damping too;
thresholds are in `mjx_envs.tasks.predicates`. What differs, and why:

- Only surfaces a gripper or an object can reach collide, each as one box or capsule (LIBERO uses
  9-36 boxes per fixture); everything else renders only. Handles and the knob ridge are boxes: a
  capsule finger pad on a box touches at both ends of its segment (2 contact slots), a couple that
  keeps a pinched bar from pivoting (a capsule bar would give one), and the scripted experts'
  obstacle model (`mjx_envs.experts.obstacles`) reads fixture boxes exactly.
- The cabinet is `mjx_envs.objects.tabletop.wooden_cabinet` (shell, drawer fronts, top tray, region
  sites) plus LIBERO's drawer handles: a bar 0.024 m in front of each drawer front, with a 0.016 m
  gap behind it, so a finger can hook it or the gripper can pinch it and pull. The middle and
  bottom drawer fronts render only (their handles collide), keeping the cabinet at six colliding
  primitives.
- The stove knob is LIBERO's ridge (0.024 m wide, 0.069 m long along x, towards the burner; 0.024
  m tall here, LIBERO's is taller) on a disc, on the hinge `knob_joint` (range [-0.005, 2.1],
  damping 1): pinch the ridge across y and turn the hand about z.
- The wine rack keeps LIBERO's upper tilted shelf (31.5 deg, rising away from the front) with its
  front lip and LIBERO's `top_region` site; the lower shelf and the stand render only, and the post
  stops below the shelf so a bottle can lie anywhere along it.
- The microwave keeps LIBERO's shell boxes (walls, floor; the top renders only) and door (panel
  box, vertical handle capsule) on the hinge `door_joint` at the front-left corner, range
  [-2.094, 0] (negative opens towards the front), damping 0.5.

Frames follow LIBERO: origin at the bottom centre; drawers, the rack's lip and the microwave door
face -y.
"""

from __future__ import annotations

import dataclasses
import math

from mjx_envs.objects import tabletop
from mjx_envs.objects.base import Articulation, Geom, ObjectModel, Site, box

METAL = tabletop.METAL
DARK_METAL = tabletop.DARK_METAL
LIGHT_WOOD = (0.72, 0.56, 0.38, 1.0)
MAHOGANY = (0.40, 0.16, 0.10, 1.0)
KNOB_BLACK = (0.1, 0.1, 0.1, 1.0)
MICRO_BLACK = (0.2, 0.2, 0.2, 1.0)
MICRO_GLASS = (0.35, 0.37, 0.4, 1.0)

# A capsule's axis is its local z; this turns it onto y.
_ALONG_Y = (math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0)


def _about_x(angle: float) -> tuple[float, float, float, float]:
  return (math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0)


# ---- wooden cabinet ------------------------------------------------------------------------------

# LIBERO's handle bars (`wooden_cabinet_<level>_handle` boxes): half-thickness, half-length (along
# x), height per drawer, x of the centre and of the two posts, and how far the bar's axis stands in
# front of the drawer front's outer face (LIBERO: 0.0236 m, leaving a 0.0156 m gap behind the bar).
# The standoff is kept from our fronts, which sit 7 mm further out than LIBERO's.
HANDLE_RADIUS = 0.008
HANDLE_HALF_LENGTH = 0.04445
HANDLE_STANDOFF = 0.0236
HANDLE_X = -0.00278
HANDLE_Z = {"top": 0.18393, "middle": 0.11041, "bottom": 0.04114}
_HANDLE_POSTS_X = (0.02916, -0.03560)


def _handle(level: str, face_y: float) -> tuple[Geom, ...]:
  """The bar (a colliding box along x) and its two render-only posts, for a front at `face_y`."""
  z, y = HANDLE_Z[level], face_y - HANDLE_STANDOFF
  bar = box((HANDLE_HALF_LENGTH, HANDLE_RADIUS, HANDLE_RADIUS), (HANDLE_X, y, z), METAL)
  half_y = 0.5 * HANDLE_STANDOFF
  posts = tuple(box((0.005, half_y, 0.0055), (x, face_y - half_y, z), METAL, collide=False)
                for x in _HANDLE_POSTS_X)
  return (bar,) + posts


def wooden_cabinet(name: str) -> ObjectModel:
  """Three-drawer cabinet (0.25 x 0.19 x 0.22 m) with pullable handles.

  Sites `top_side` and `{top,middle,bottom}_region`; slide joints `{top,middle,bottom}_level`
  (range [-0.16, 0.01], negative = open towards -y, damping 50, 3 kg drawers).
  """
  base = tabletop.wooden_cabinet(name)
  arts = []
  for art in base.articulations:
    level = art.name.removesuffix("_drawer")
    front = art.geoms[0]  # tabletop's drawer front box, facing -y
    face_y = front.pos[1] - front.size[1]
    # tabletop's render-only handle block would fill the gap behind the bar: drop it.
    geoms = tuple(g for g in art.geoms if g.collide or g.rgba != METAL)
    if level != "top":
      # Only the top drawer holds objects (LIBERO-Spatial/Goal); the other fronts render, and
      # their handles take the pushes and pulls (one box per drawer instead of two).
      geoms = tuple(dataclasses.replace(g, collide=False, visible=True) for g in geoms)
    arts.append(dataclasses.replace(art, geoms=geoms + _handle(level, face_y)))
  return dataclasses.replace(base, articulations=tuple(arts))


# ---- flat stove ----------------------------------------------------------------------------------

BURNER_X = 0.15  # burner centre along +x from the knob (LIBERO's `burner` body)
KNOB_RIDGE_HALF = (0.012, 0.0345)  # LIBERO's ridge: half-width (y), half-length (x, to the burner)
KNOB_RIDGE_Z = (0.014, 0.038)  # ridge bottom and top above the stove origin


def flat_stove(name: str) -> ObjectModel:
  """Flat stove: a 0.19 m square burner block beside a turnable knob.

  Site `cook_region` (LIBERO's 0.075 x 0.075 x 0.0025 half-size, on the burner); hinge
  `knob_joint` (about z, range [-0.005, 2.1]; on at >= 0.5 rad).
  """
  geoms = (
    box((0.095, 0.095, 0.02), (BURNER_X, 0, 0.02), DARK_METAL),
    Geom("cylinder", (0.07, 0.0015), (BURNER_X, 0, 0.0415), tabletop.BURNER, collide=False),
    Geom("cylinder", (0.035, 0.004), (0.0, 0, 0.004), DARK_METAL, collide=False),
  )
  r = 0.5 * (KNOB_RIDGE_Z[1] - KNOB_RIDGE_Z[0])
  ridge_z = 0.5 * (KNOB_RIDGE_Z[0] + KNOB_RIDGE_Z[1])
  knob = Articulation(
    "knob", "knob_joint", "hinge", (0.0, 0.0, 1.0), (-0.005, 2.1), 1.0,
    geoms=(
      Geom("cylinder", (0.034, 0.006), (0, 0, 0.008), KNOB_BLACK, collide=False),
      # Fingers closing along y pinch the ridge, and turning the hand about z turns the knob.
      box((KNOB_RIDGE_HALF[1], KNOB_RIDGE_HALF[0], r), (0, 0, ridge_z), KNOB_BLACK),
    ))
  sites = (Site("cook_region", (BURNER_X, 0, 0.02), (0.075, 0.075, 0.0025)),)
  return ObjectModel("flat_stove", name, movable=False, geoms=geoms, sites=sites,
                     articulations=(knob,), bottom_z=0.0, top_z=0.04)


# ---- wine rack -----------------------------------------------------------------------------------

# LIBERO's upper shelf board and its front lip (`wine_rack_planes` / `_stoppers`, their boxes
# turned into this frame): the board rises towards +y at 31.5 deg, the lip stands on its low edge.
RACK_SHELF_TILT = math.atan2(0.041, 0.067)
_SHELF_POS = (0.0, -0.0061, 0.25118)
_SHELF_HALF = (0.134, 0.079, 0.0045)  # along x, along the slope, thickness
_LIP_POS = (0.0, -0.07477, 0.22072)
_TOP_REGION_POS = (0.0, -0.08003, 0.21745)
_TOP_REGION_QUAT = (0.8549119, -0.5187733, 0.0, 0.0)
_TOP_REGION_HALF = (0.10087, 0.02200, 0.00251)


def wine_rack(name: str) -> ObjectModel:
  """Wine rack: a tilted shelf with a front lip on a stand; site `top_region` (LIBERO's pose).

  A bottle laid on the shelf with its axis up the slope slides onto the lip; LIBERO's `On(bottle,
  wine_rack_1_top_region)` then holds (bottle origin, its base, in the site's band) as long as the
  bottle touches the rack.
  """
  tilt = _about_x(RACK_SHELF_TILT)
  geoms = (
    box(_SHELF_HALF, _SHELF_POS, LIGHT_WOOD, quat=tilt),
    # The lip: LIBERO's stopper is 2 mm thick; 8 mm here so a float32 contact cannot tunnel.
    box((0.132, 0.004, 0.012), _LIP_POS, LIGHT_WOOD, quat=tilt),
    # Render-only: the lower shelf with its lip, the base plate, feet and the post.
    box(_SHELF_HALF, (0.0, -0.04273, 0.12727), LIGHT_WOOD, collide=False, quat=tilt),
    box((0.132, 0.004, 0.012), (0.0, -0.10912, 0.09735), LIGHT_WOOD, collide=False, quat=tilt),
    box((0.093, 0.066, 0.0045), (0.0, 0.0, 0.0066), MAHOGANY, collide=False),
    box((0.09, 0.0045, 0.0141), (0.0, 0.0, 0.0205), MAHOGANY, collide=False),
    box((0.0076, 0.009, 0.085), (0.0, 0.015, 0.095), MAHOGANY, collide=False),
  )
  sites = (Site("top_region", _TOP_REGION_POS, _TOP_REGION_HALF, _TOP_REGION_QUAT),)
  return ObjectModel("wine_rack", name, movable=False, geoms=geoms, sites=sites, bottom_z=0.0,
                     top_z=0.29)


# ---- microwave -----------------------------------------------------------------------------------

DOOR_HINGE_POS = (-0.1725, -0.088, 0.096)
DOOR_RANGE = (-2.094, 0.0)


def microwave(name: str) -> ObjectModel:
  """Microwave (0.35 x 0.22 x 0.19 m) with a hinged door; sites `top_side`, `heating_region`.

  Hinge `door_joint` about z at the front-left corner, range [-2.094, 0]: open below -1.3 rad,
  closed above -0.005 rad (LIBERO's thresholds).
  """
  shell = (
    box((0.0145, 0.09955, 0.0935), (-0.158, 0.0115, 0.0935), MICRO_BLACK),  # left wall
    # LIBERO's control panel and the front frame beside the door, merged into one box.
    box((0.0545, 0.1109, 0.0935), (0.118, 0.0004, 0.0935), MICRO_BLACK),
    box((0.1035, 0.015, 0.0935), (-0.0405, 0.0955, 0.0935), MICRO_BLACK),  # back wall
    # The top only renders: a hand carrying a mug in through the door may pass it (LIBERO would
    # block it), which keeps the microwave at six colliding primitives.
    box((0.1035, 0.0845, 0.0095), (-0.04, -0.0035, 0.1775), MICRO_BLACK, collide=False),
    box((0.1035, 0.084, 0.012), (-0.04, -0.004, 0.012), MICRO_BLACK),  # floor
  )
  # Door, in the hinge frame (LIBERO's `microdoorroot`): the panel and a vertical handle bar.
  door = Articulation(
    "door", "door_joint", "hinge", (0.0, 0.0, 1.0), DOOR_RANGE, 0.5,
    geoms=(
      box((0.1295, 0.012, 0.0925), (0.1295, -0.013, 0.0), MICRO_BLACK),
      box((0.09, 0.0005, 0.06), (0.11, -0.0255, 0.0), MICRO_GLASS, collide=False),
      Geom("capsule", (0.01, 0.065), (0.2375, -0.054, 0.0), METAL),
      Geom("capsule", (0.01, 0.015), (0.2375, -0.0375, 0.065), METAL, collide=False,
           quat=_ALONG_Y),
      Geom("capsule", (0.01, 0.015), (0.2375, -0.0375, -0.065), METAL, collide=False,
           quat=_ALONG_Y),
    ),
    mass=0.26, pos=DOOR_HINGE_POS)
  sites = (
    Site("top_side", (0.0, 0.01, 0.20), (0.12, 0.0835, 0.005)),
    Site("heating_region", (0.0, 0.01, 0.096), (0.12, 0.0835, 0.08)),
  )
  return ObjectModel("microwave", name, movable=False, geoms=shell, sites=sites,
                     articulations=(door,), bottom_z=0.0, top_z=0.187)


__all__ = ["flat_stove", "microwave", "wine_rack", "wooden_cabinet"]
