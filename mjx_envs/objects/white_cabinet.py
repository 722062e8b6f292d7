"""LIBERO's white cabinet (KITCHEN_SCENE4/5 of LIBERO-10/90) as a primitive compound.

libero.md gives no sizes for `articulated_objects/white_cabinet.xml`, so this is the three-drawer
`mjx_envs.objects.fixtures.wooden_cabinet` (same outer size, drawer joints
`{top,middle,bottom}_level` with LIBERO's range [-0.16, 0.01] and damping 50, region sites,
handles) painted white, with two changes that LIBERO-10's "put the black bowl in the bottom drawer
of the cabinet and close it" needs:

- the shell is hollow: only its top slab collides (it carries `top_side`); the side walls, back and
  bottom render only. The wooden cabinet's shell is one solid box, which a bowl riding in a drawer
  would hit as the drawer closes (a mover keeps its pair with the fixture's root body,
  `mjx_envs.tasks.scene._prune_pairs`);
- the bottom drawer has the open-top tray (its bottom and front collide) and the top drawer keeps
  only its handle colliding, so the cabinet still has six colliding primitives.
"""

from __future__ import annotations

import dataclasses

from mjx_envs.objects import fixtures, tabletop
from mjx_envs.objects.base import ObjectModel, box

WHITE = (0.9, 0.9, 0.88, 1.0)
OFF_WHITE = (0.82, 0.82, 0.8, 1.0)
_SLAB_HALF_Z = 0.006


def _paint(geoms, rgba):
  # Handles keep their metal; wood turns white.
  return tuple(g if g.rgba == fixtures.METAL else dataclasses.replace(g, rgba=rgba) for g in geoms)


def white_cabinet(name: str) -> ObjectModel:
  """Three-drawer white cabinet, 0.25 x 0.19 x 0.22 m; the bottom drawer holds objects.

  Sites `top_side` and `{top,middle,bottom}_region`; slide joints `{top,middle,bottom}_level`
  (negative = open towards -y).
  """
  base = fixtures.wooden_cabinet(name)
  (shell,) = base.geoms
  (sx, sy, sz), (px, py, _) = shell.size, shell.pos
  t = 0.006  # render-only wall thickness
  geoms = (
    box((sx, sy, _SLAB_HALF_Z), (px, py, 2 * sz - _SLAB_HALF_Z), WHITE),
    box((t, sy, sz), (px - sx + t, py, sz), WHITE, collide=False),
    box((t, sy, sz), (px + sx - t, py, sz), WHITE, collide=False),
    box((sx, t, sz), (px, py + sy - t, sz), WHITE, collide=False),
    box((sx, sy, t), (px, py, t), WHITE, collide=False),
  )
  arts = {a.name: a for a in base.articulations}
  top, middle, bottom = arts["top_drawer"], arts["middle_drawer"], arts["bottom_drawer"]
  is_bar = lambda g: g.collide and g.rgba == fixtures.METAL  # the handle (`fixtures._handle`)
  # The top drawer's tray (every wooden geom behind its front) copied down to the bottom drawer.
  dz = bottom.geoms[0].pos[2] - top.geoms[0].pos[2]
  tray = tuple(dataclasses.replace(g, pos=(g.pos[0], g.pos[1], g.pos[2] + dz))
               for g in top.geoms[1:] if g.rgba == tabletop.MID_WOOD)
  top_geoms = tuple(g if is_bar(g) else dataclasses.replace(g, collide=False, visible=True)
                    for g in top.geoms)
  bottom_geoms = (dataclasses.replace(bottom.geoms[0], collide=True),) + bottom.geoms[1:] + tray
  new_arts = (dataclasses.replace(top, geoms=_paint(top_geoms, OFF_WHITE)),
              dataclasses.replace(middle, geoms=_paint(middle.geoms, OFF_WHITE)),
              dataclasses.replace(bottom, geoms=_paint(bottom_geoms, OFF_WHITE)))
  return dataclasses.replace(base, type_name="white_cabinet", geoms=geoms,
                             articulations=new_arts)


__all__ = ["white_cabinet"]
