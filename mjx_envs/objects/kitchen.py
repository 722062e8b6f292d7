"""Kitchen-scene objects of LIBERO-Goal / LIBERO-90 as primitive compounds (the wine bottle so far).

Sizes come from LIBERO's collision boxes (`turbosquid_objects/wine_bottle/wine_bottle.xml`, mesh
scale 0.5 applied). The origin is at the bottom, as in LIBERO's model. Mass: LIBERO's density 100
gives 8 g for the bottle; like the groceries (`mjx_envs.objects.groceries._mass`) it gets the
`HOPE_MIN_MASS` floor, so the 20 N finger servos do not shoot it out of a grasp under MJX.
"""

from __future__ import annotations

import math

from mjx_envs.objects.base import HOPE_DENSITY, HOPE_MIN_MASS, Geom, ObjectModel, box

BOTTLE_GREEN = (0.05, 0.16, 0.06, 1.0)
LABEL = (0.85, 0.8, 0.65, 1.0)
CORK = (0.6, 0.45, 0.3, 1.0)

WINE_BOTTLE_BODY_HALF = (0.015, 0.015, 0.036)  # LIBERO's main box
WINE_BOTTLE_HEIGHT = 0.158  # top of LIBERO's neck box


def wine_bottle(name: str) -> ObjectModel:
  """Upright wine bottle, 0.158 m tall: a 0.03 m square body box and a capsule neck."""
  hx, hy, hz = WINE_BOTTLE_BODY_HALF
  neck_r, neck_z0 = 0.0065, 0.074  # LIBERO's shoulder box starts at 0.074 m
  neck_half = 0.5 * (WINE_BOTTLE_HEIGHT - neck_z0) - neck_r
  geoms = (
    Geom("cylinder", (0.0175, hz), (0, 0, hz), BOTTLE_GREEN, collide=False),
    Geom("cylinder", (0.0178, 0.018), (0, 0, 0.035), LABEL, collide=False),
    Geom("cylinder", (0.0115, 0.007), (0, 0, 2 * hz + 0.007), BOTTLE_GREEN, collide=False),
    Geom("cylinder", (0.0062, 0.004), (0, 0, WINE_BOTTLE_HEIGHT - 0.004), CORK, collide=False),
    # Collision: the body box (base layer, stands on the table) and the neck, which only other
    # objects and the robot meet ("body" layer).
    box((hx, hy, hz), (0, 0, hz), BOTTLE_GREEN, visible=False),
    Geom("capsule", (neck_r, neck_half), (0, 0, neck_z0 + neck_r + neck_half), BOTTLE_GREEN,
         layer="body"),
  )
  mass = max(HOPE_DENSITY * sum(g.volume() for g in geoms if g.collide), HOPE_MIN_MASS)
  return ObjectModel("wine_bottle", name, movable=True, geoms=geoms, mass=mass,
                     radius=math.hypot(hx, hy), bottom_z=0.0, top_z=WINE_BOTTLE_HEIGHT)
