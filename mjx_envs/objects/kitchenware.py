"""LIBERO-10 kitchenware as primitive compounds: mugs, moka pot, frying pan.

LIBERO's models are scanned (`stable_scanned_objects/{porcelain_mug,red_coffee_mug,
white_yellow_mug}`) or TurboSquid meshes (`moka_pot`, `chefmate_8_frypan`); libero.md gives none of
their sizes, so the sizes here are our estimates of the real objects (a ~8 cm mug, a ~12 cm
two-chamber moka pot, an 8-inch pan), not LIBERO's collision boxes. Origins are at the bottom, as
for LIBERO's scanned objects, so `On(x, <support>)` reads the resting height directly.

Collision shapes follow the bowl's recipe (`mjx_envs.objects.tabletop.akita_black_bowl`), because
MJX pays for every candidate geom pair:
- a mug is a square foot box (base layer: stands on tables, plates, the microwave floor), eight
  render-only walls with four hidden boxes in the "grip" layer (the rim the gripper pinches, robot
  only) and a render-only handle;
- the moka pot is a lower chamber box (base layer) and an upper chamber box in the "body" layer
  (other objects and the robot, never its support); handle, spout and lid knob render only;
- the frying pan is a flat floor box (base layer) and a handle box in the "body" layer; its rim
  renders only.
Facing (`ObjectModel.yaw_range`, drawn by the init-state sampler). LIBERO turns every mug class by
a fixed -pi/2 "about x" and the moka pot by 0, which its samplers turn into world yaws of -pi/2 and
pi (`mjx_envs.tasks.init_states`). In LIBERO's asset frames the porcelain mug's handle is on -x,
the other two mugs' on +x and the moka pot's on +y (their collision boxes), so in the world the
porcelain mug's handle points to +y (agentview's right) and the yellow-and-white and red mugs' and
the moka pot's to -y. These stand-ins have their handles on +x (mugs) and -x (moka pot); their
yaws below put the handles where LIBERO's are. The frying pan keeps yaw 0 (handle to -x, towards
the robot; LIBERO's points to +y): no LIBERO-10 task moves it, and the sampler's footprint boxes
are symmetric about the origin, so a handle along y would block the table on both sides of it.

Masses: scanned objects in LIBERO weigh tens of grams (the bowl 0.058 kg); these get 0.1-0.15 kg,
at or above `base.HOPE_MIN_MASS`, for the reason given in `mjx_envs.objects.groceries._mass`
(lighter objects were shot out of MJX grasps by the 20 N finger servos).
"""

from __future__ import annotations

import math

from mjx_envs.objects.base import Geom, ObjectModel, box, ring_walls

PORCELAIN_WHITE = (0.94, 0.94, 0.92, 1.0)
MUG_YELLOW = (0.95, 0.8, 0.25, 1.0)
MUG_RED = (0.72, 0.08, 0.07, 1.0)
ALUMINIUM = (0.7, 0.7, 0.72, 1.0)
BAKELITE = (0.08, 0.08, 0.08, 1.0)
PAN_BLACK = (0.12, 0.12, 0.13, 1.0)

# Shared by the three mugs: the foot box's half-width, the wall thickness, the mass.
MUG_FOOT_HALF = 0.028
MUG_WALL = 0.005
MUG_MASS = 0.1


def _mug(type_name: str, name: str, radius: float, height: float, body_rgba, accent_rgba,
         handle_yaw: float) -> ObjectModel:
  """A mug: foot box, flared render walls with grip boxes, an accent band and a side handle.

  Args:
    type_name, name: BDDL type and instance name.
    radius: wall apothem at the rim (m); the foot's is 2 mm less.
    height: rim height above the origin (m).
    body_rgba: colour of the walls and foot.
    accent_rgba: colour of the band under the rim and of the handle (the "yellow" of the
      yellow-and-white mug).
    handle_yaw: world direction of the handle in LIBERO's initial states [rad] (module
      docstring); the handle is on +x here, so this is also the sampled yaw.
  """
  walls = ring_walls(8, radius - 0.002, radius, 0.005, height, MUG_WALL, body_rgba)
  handle_x = radius + 0.012
  geoms = (
    box((MUG_FOOT_HALF, MUG_FOOT_HALF, 0.003), (0, 0, 0.003), body_rgba),
    Geom("cylinder", (radius - 0.001, 0.0025), (0, 0, 0.0035), body_rgba, collide=False),
    Geom("cylinder", (radius + 0.0005, 0.008), (0, 0, height - 0.012), accent_rgba,
         collide=False),
    # The handle: two spokes and an upright bar on +x, drawn only (the rim is where it is held).
    box((0.009, 0.004, 0.004), (radius + 0.004, 0, 0.7 * height), accent_rgba, collide=False),
    box((0.009, 0.004, 0.004), (radius + 0.004, 0, 0.3 * height), accent_rgba, collide=False),
    Geom("capsule", (0.005, 0.2 * height), (handle_x, 0, 0.5 * height), accent_rgba,
         collide=False),
  ) + walls
  return ObjectModel(type_name, name, movable=True, geoms=geoms, mass=MUG_MASS,
                     radius=radius + MUG_WALL, bottom_z=0.0, top_z=height,
                     yaw_range=(handle_yaw, handle_yaw))


def porcelain_mug(name: str) -> ObjectModel:
  """The white mug: 0.08 m across, 0.075 m tall."""
  return _mug("porcelain_mug", name, 0.038, 0.075, PORCELAIN_WHITE, PORCELAIN_WHITE, math.pi / 2)


def white_yellow_mug(name: str) -> ObjectModel:
  """The yellow-and-white mug: white body, yellow band and handle; 0.08 m across, 0.08 m tall."""
  return _mug("white_yellow_mug", name, 0.038, 0.08, PORCELAIN_WHITE, MUG_YELLOW, -math.pi / 2)


def red_coffee_mug(name: str) -> ObjectModel:
  """The red coffee mug: 0.08 m across, 0.07 m tall."""
  return _mug("red_coffee_mug", name, 0.038, 0.07, MUG_RED, MUG_RED, -math.pi / 2)


MOKA_LOWER_HALF = (0.03, 0.03, 0.028)  # boiler: half-extents; it stands on its bottom face
MOKA_UPPER_HALF = (0.027, 0.027, 0.03)  # collector above the waist
MOKA_WAIST = 0.062  # bottom of the collector above the origin
MOKA_HEIGHT = MOKA_WAIST + 2 * MOKA_UPPER_HALF[2]
MOKA_MASS = 0.15


def moka_pot(name: str) -> ObjectModel:
  """Moka pot: a 6 cm square boiler under a narrower collector, 0.122 m tall; handle on -x."""
  lx, ly, lz = MOKA_LOWER_HALF
  ux, uy, uz = MOKA_UPPER_HALF
  upper_z = MOKA_WAIST + uz
  geoms = (
    # Render: octagon-like chambers as a box turned 45 degrees over each collision box, the waist,
    # the lid knob, the spout on +x and the black handle on -x.
    box((lx, ly, lz), (0, 0, lz), ALUMINIUM),
    box((0.9 * lx, 0.9 * ly, lz), (0, 0, lz), ALUMINIUM, collide=False,
        quat=(math.cos(math.pi / 8), 0.0, 0.0, math.sin(math.pi / 8))),
    box((0.022, 0.022, 0.003), (0, 0, MOKA_WAIST - 0.003), ALUMINIUM, collide=False),
    box((ux, uy, uz), (0, 0, upper_z), ALUMINIUM, layer="body"),
    box((0.9 * ux, 0.9 * uy, uz), (0, 0, upper_z), ALUMINIUM, collide=False,
        quat=(math.cos(math.pi / 8), 0.0, 0.0, math.sin(math.pi / 8))),
    Geom("sphere", (0.007,), (0, 0, MOKA_HEIGHT + 0.004), BAKELITE, collide=False),
    box((0.012, 0.006, 0.008), (ux + 0.01, 0, MOKA_HEIGHT - 0.012), ALUMINIUM, collide=False),
    box((0.006, 0.006, 0.028), (-ux - 0.018, 0, upper_z - 0.004), BAKELITE, collide=False),
    box((0.009, 0.005, 0.004), (-ux - 0.008, 0, upper_z + 0.022), BAKELITE, collide=False),
    box((0.009, 0.005, 0.004), (-ux - 0.008, 0, upper_z - 0.028), BAKELITE, collide=False),
  )
  # Handle on -x here; LIBERO's points to world -y (module docstring): a quarter turn.
  return ObjectModel("moka_pot", name, movable=True, geoms=geoms, mass=MOKA_MASS,
                     radius=math.hypot(lx, ly), bottom_z=0.0, top_z=MOKA_HEIGHT,
                     yaw_range=(math.pi / 2, math.pi / 2))


FRYPAN_FLOOR_HALF = (0.075, 0.075, 0.004)
FRYPAN_RADIUS = 0.1
# Handle along -x (towards the robot). Sampled placements keep footprints (boxes symmetric about
# the origin) apart, so a handle along y would reserve the table on both sides of the pan in y.
FRYPAN_HANDLE_HALF = (0.08, 0.012, 0.006)


def chefmate_8_frypan(name: str) -> ObjectModel:
  """8-inch frying pan: 0.2 m across, 0.035 m deep, with a 0.16 m handle towards -x."""
  fx, fy, fz = FRYPAN_FLOOR_HALF
  hx, hy, hz = FRYPAN_HANDLE_HALF
  rim = ring_walls(12, FRYPAN_RADIUS - 0.012, FRYPAN_RADIUS, 0.004, 0.035, 0.004, PAN_BLACK,
                   colliding_every=100)[:12]  # the rim renders only: drop the grip boxes
  geoms = (
    Geom("cylinder", (FRYPAN_RADIUS - 0.012, fz), (0, 0, fz), PAN_BLACK, collide=False),
    box((fx, fy, fz), (0, 0, fz), PAN_BLACK, visible=False),
    box((hx, hy, hz), (-(FRYPAN_RADIUS + hx - 0.01), 0, 0.03), BAKELITE, layer="body"),
  ) + rim
  return ObjectModel("chefmate_8_frypan", name, movable=True, geoms=geoms, mass=0.15,
                     radius=FRYPAN_RADIUS, bottom_z=0.0, top_z=0.035)


__all__ = ["chefmate_8_frypan", "moka_pot", "porcelain_mug", "red_coffee_mug",
           "white_yellow_mug"]
