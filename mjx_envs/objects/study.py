"""Study-scene objects of LIBERO-10/90 as primitive compounds: the desk caddy and the black book.

libero.md gives no sizes for LIBERO's `desk_caddy` (a fixture with four compartments, sites
`{back,front,left,right}_contain_region`); the caddy's sizes here are our estimates of a desk
organiser, not LIBERO's collision boxes. The book is LIBERO's single collision box.

Caddy layout, in its own frame (origin at the bottom centre; LIBERO's STUDY scenes place it with
yaw pi, which turns its -x side towards the agentview camera): a 0.18 x 0.26 m tray with 0.1 m
walls, a back slot (+x, 4 cm wide, where a book stands upright), a front slot (-x) and between
them a left (+y) and a right (-y) compartment. Which side LIBERO calls front and left is our
reading (front faces the camera, left is the camera's left once the caddy is turned by pi).
Only the floor, the four outer walls and the back slot's divider collide (six boxes); the other
two dividers render only, so an object can cross them (nothing in LIBERO-10 pushes one there).
Known deviation: LIBERO's `desk_caddy` asset (17 collision boxes) is about 0.15 x 0.43 m with its
compartments in a row along y (right, then back/front split in x, then left) and a 5.5 cm back
slot (`back_contain_region` half-size 0.028 x 0.062 x 0.060); this one is not a copy of it.

The book stands upright, as in LIBERO: LIBERO's `black_book` asset has one collision box,
0.0287 x 0.110 x 0.134 m (thickness along x, width along y, height along z, origin at its bottom),
and its sampler only turns it about the vertical (`mjx_envs.tasks.init_states`), by a yaw in
[-3pi/4, -pi/2] (`BlackBook.rotation` (-pi/2, -pi/4) about "x"). Same box and yaw here (centred on
the origin in xy; LIBERO's is 1.2 cm off-centre in y). The gripper pinches it across its
thickness at its top edge. 0.15 kg (a mass floor, as `mjx_envs.objects.groceries._mass`
explains; LIBERO's density 100 would give 0.042 kg).
"""

from __future__ import annotations

import math

from mjx_envs.objects.base import ObjectModel, Site, box

CADDY_GREY = (0.32, 0.33, 0.36, 1.0)
BOOK_BLACK = (0.06, 0.06, 0.07, 1.0)
PAGES = (0.92, 0.9, 0.84, 1.0)

CADDY_HALF = (0.09, 0.13)  # outer half-extents in x and y
CADDY_WALL_HEIGHT = 0.1
CADDY_FLOOR = 0.01  # floor thickness: the floor's top above the origin
CADDY_T = 0.003  # half wall thickness
BACK_DIVIDER_X = 0.04  # the divider between the back slot and the middle compartments
FRONT_DIVIDER_X = -0.04
# LIBERO's `In` reads only the object's origin (at the bottom of every LIBERO-10 object that goes
# in the caddy). With the regions up to the rim, a book lying across the back slot's walls had its
# origin 1-3 mm under the rim and counted as in; 3 cm under the rim it must have gone down the slot.
CONTAIN_BELOW_RIM = 0.03


def desk_caddy(name: str) -> ObjectModel:
  """Desk caddy with back / front / left / right compartments (module docstring)."""
  hx, hy = CADDY_HALF
  hz = 0.5 * CADDY_WALL_HEIGHT
  geoms = (
    box((hx, hy, 0.5 * CADDY_FLOOR), (0, 0, 0.5 * CADDY_FLOOR), CADDY_GREY),
    box((CADDY_T, hy, hz), (hx - CADDY_T, 0, hz), CADDY_GREY),  # back outer wall (+x)
    box((CADDY_T, hy, hz), (-hx + CADDY_T, 0, hz), CADDY_GREY),  # front outer wall (-x)
    box((hx, CADDY_T, hz), (0, hy - CADDY_T, hz), CADDY_GREY),  # left outer wall (+y)
    box((hx, CADDY_T, hz), (0, -hy + CADDY_T, hz), CADDY_GREY),  # right outer wall (-y)
    box((CADDY_T, hy, hz), (BACK_DIVIDER_X, 0, hz), CADDY_GREY),
    box((CADDY_T, hy, 0.8 * hz), (FRONT_DIVIDER_X, 0, 0.8 * hz), CADDY_GREY, collide=False),
    box((0.5 * (BACK_DIVIDER_X - FRONT_DIVIDER_X), CADDY_T, 0.8 * hz),
        (0.5 * (BACK_DIVIDER_X + FRONT_DIVIDER_X), 0, 0.8 * hz), CADDY_GREY, collide=False),
  )
  # Compartment volumes between the walls, from the floor to `CONTAIN_BELOW_RIM` under the rim.
  inner_y = hy - 2 * CADDY_T
  top = CADDY_WALL_HEIGHT - CONTAIN_BELOW_RIM
  zc, zh = 0.5 * (CADDY_FLOOR + top), 0.5 * (top - CADDY_FLOOR)
  slot = lambda x0, x1: (0.5 * (x0 + x1), 0.5 * (x1 - x0) - CADDY_T)
  bx, bh = slot(BACK_DIVIDER_X, hx - CADDY_T)
  fx, fh = slot(-hx + CADDY_T, FRONT_DIVIDER_X)
  mx, mh = slot(FRONT_DIVIDER_X, BACK_DIVIDER_X)
  half_y = 0.5 * inner_y - CADDY_T
  sites = (
    Site("back_contain_region", (bx, 0, zc), (bh, inner_y, zh)),
    Site("front_contain_region", (fx, 0, zc), (fh, inner_y, zh)),
    Site("left_contain_region", (mx, 0.5 * inner_y, zc), (mh, half_y, zh)),
    Site("right_contain_region", (mx, -0.5 * inner_y, zc), (mh, half_y, zh)),
  )
  return ObjectModel("desk_caddy", name, movable=False, geoms=geoms, sites=sites, bottom_z=0.0,
                     top_z=CADDY_WALL_HEIGHT)


BOOK_HALF = (0.01434, 0.05519, 0.0672)  # LIBERO's collision box (half-extents)
BOOK_MASS = 0.15
BOOK_YAW = (-0.75 * math.pi, -0.5 * math.pi)  # LIBERO's sampled yaw (module docstring)


def black_book(name: str) -> ObjectModel:
  """A black hardback standing on its bottom edge: 0.029 x 0.11 x 0.134 m, spine on -y."""
  hx, hy, hz = BOOK_HALF
  geoms = (
    box(BOOK_HALF, (0, 0, hz), BOOK_BLACK),
    # The page edge between the covers, on the +y face and the top (render only).
    box((hx - 0.003, 0.0005, hz - 0.004), (0, hy + 0.0005, hz), PAGES, collide=False),
    box((hx - 0.003, hy - 0.004, 0.0005), (0, 0, 2 * hz + 0.0005), PAGES, collide=False),
  )
  return ObjectModel("black_book", name, movable=True, geoms=geoms, mass=BOOK_MASS,
                     radius=math.hypot(hx, hy), bottom_z=0.0, top_z=2 * hz, yaw_range=BOOK_YAW)


__all__ = ["black_book", "desk_caddy"]
