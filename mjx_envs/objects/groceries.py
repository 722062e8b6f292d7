"""LIBERO-Object groceries (HOPE objects) and the basket as primitive compounds.

Dimensions come from LIBERO's collision boxes for each `stable_hope_objects/<name>` model (with the
mesh scale applied). Poses follow how LIBERO rotates each mesh (`envs/objects/hope_objects.py`):
- cream cheese, butter, chocolate pudding (rotation 0): flat boxes lying on their largest face;
- alphabet soup, tomato sauce (a yaw-only rotation of a mesh whose axis is horizontal) and bbq
  sauce (a quarter turn about x of a mesh whose axis is vertical): lying on their side;
- ketchup, salad dressing, milk, orange juice (x then z quarter turns of a mesh whose long axis is
  y): upright.
This reading of LIBERO's samplers is ours (libero.md does not list poses). Lying objects have their
long axis along the object's y. As in LIBERO the origin is at the object's centre and the density
is 100 kg/m^3, with a mass floor (`HOPE_MIN_MASS`, see `_mass`). Cans render as cylinders but
collide as a box, which also keeps them from rolling (MJX-JAX has no cylinder-box pair, and the
other objects and the basket are boxes). The basket is a bottom and four walls with LIBERO's
`contain_region` site; its interior is 0.125 x 0.117 m, so a 0.146 m bottle only fits upright or
diagonally.
"""

from __future__ import annotations

import math

from mjx_envs.objects.base import HOPE_DENSITY, HOPE_MIN_MASS, Geom, ObjectModel, Site, box
# Rotates a cylinder's axis from z to y.
_ALONG_Y = (math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0)
# Geom priority of the groceries and the basket: their friction (0.95), not the pads' 2, governs a
# pinch (`ObjectModel.contact_priority`). Measured on the CPU, LIBERO-Object alphabet soup states
# 0-7: 2/8 successes with the can flung at up to 6.9 m/s, 8/8 with the priority.
PINCH_PRIORITY = 1


def _mass(geoms) -> float:
  """LIBERO's density 100 over the collision volume, but at least `HOPE_MIN_MASS` (0.1 kg).

  At density 100 every grocery weighs 5-35 g (real ones weigh 0.2-0.4 kg). Squeezed by the 20 N
  finger servos, MJX-JAX (float32, the arena's 4 Newton iterations) shot such light objects out of
  the grasp in our pick tests (the 20 g can and the 6 g cream cheese flew off); at 0.1 kg the
  same grasps held. So all groceries weigh 0.1 kg here; the basket (0.145 kg) keeps LIBERO's.
  """
  return max(HOPE_DENSITY * sum(g.volume() for g in geoms if g.collide), HOPE_MIN_MASS)


def _can(type_name: str, name: str, radius: float, half_len: float, label, lid) -> ObjectModel:
  """A can lying on its side: a label cylinder and a lid band over a box collision proxy."""
  lid_half = 0.2 * half_len
  geoms = (
    Geom("cylinder", (radius, half_len - lid_half), (0, -lid_half, 0), label, collide=False,
         quat=_ALONG_Y),
    Geom("cylinder", (radius, lid_half), (0, half_len - lid_half, 0), lid, collide=False,
         quat=_ALONG_Y),
    # Box proxy: side faces 3 mm inside the round wall, 1 mm shy of it below (so the drawn can
    # meets the floor), corners outside it. A box does not roll.
    box((radius - 0.003, half_len, radius - 0.001), (0, 0, 0), label, visible=False),
  )
  return ObjectModel(type_name, name, movable=True, geoms=geoms, mass=_mass(geoms),
                     contact_priority=PINCH_PRIORITY,
                     radius=math.hypot(radius, half_len), bottom_z=-(radius - 0.001),
                     top_z=radius)


def _flat_box(type_name: str, name: str, half, rgba, band) -> ObjectModel:
  """A carton lying flat, with a thin render-only band on top (the printed face)."""
  geoms = (
    box(half, (0, 0, 0), rgba),
    box((half[0] * 0.7, half[1] * 0.6, 0.0004), (0, 0, half[2] + 0.0004), band, collide=False),
  )
  return ObjectModel(type_name, name, movable=True, geoms=geoms, mass=_mass(geoms),
                     contact_priority=PINCH_PRIORITY,
                     radius=math.hypot(half[0], half[1]), bottom_z=-half[2], top_z=half[2])


def _bottle_lying(type_name: str, name: str, body_half, neck_half, rgba,
                  neck_rgba) -> ObjectModel:
  """A bottle lying on its side along y: body box then a narrower neck box, centred on the length.

  Args:
    body_half, neck_half: (half width, half thickness, half length) of body and neck; the bottle
      rests on its wider face, so the thickness is vertical.
  """
  total = body_half[2] + neck_half[2]
  yb = -total + body_half[2]
  yn = -total + 2 * body_half[2] + neck_half[2]
  geoms = (
    box((body_half[0], body_half[2], body_half[1]), (0, yb, 0), rgba),
    # The neck is thinner than the body, so it never touches the floor ("body" layer).
    box((neck_half[0], neck_half[2], neck_half[1]), (0, yn, 0), neck_rgba, layer="body"),
  )
  return ObjectModel(type_name, name, movable=True, geoms=geoms, mass=_mass(geoms),
                     contact_priority=PINCH_PRIORITY,
                     radius=math.hypot(body_half[0], total), bottom_z=-body_half[1],
                     top_z=body_half[1])


def _bottle_upright(type_name: str, name: str, body_half, neck_half, rgba,
                    neck_rgba) -> ObjectModel:
  """An upright bottle: body box under a narrower neck box, centred on the whole height.

  Args:
    body_half, neck_half: (half x, half y, half height) of body and neck.
  """
  total = body_half[2] + neck_half[2]
  zb = -total + body_half[2]
  zn = -total + 2 * body_half[2] + neck_half[2]
  geoms = (
    box(body_half, (0, 0, zb), rgba),
    # The neck is above the body, so it never touches the floor ("body" layer).
    box(neck_half, (0, 0, zn), neck_rgba, layer="body"),
  )
  return ObjectModel(type_name, name, movable=True, geoms=geoms, mass=_mass(geoms),
                     contact_priority=PINCH_PRIORITY,
                     radius=math.hypot(body_half[0], body_half[1]), bottom_z=-total, top_z=total)


def _carton(type_name: str, name: str, half, rgba, cap) -> ObjectModel:
  """An upright gable-top carton: one box plus a render-only coloured top (its cap side).

  Args:
    half: (half x, half y, half height).
  """
  geoms = (
    box(half, (0, 0, 0), rgba),
    box((half[0] * 0.9, half[1] * 0.45, 0.006), (0, 0, half[2] + 0.006), cap, collide=False),
  )
  return ObjectModel(type_name, name, movable=True, geoms=geoms, mass=_mass(geoms),
                     contact_priority=PINCH_PRIORITY,
                     radius=math.hypot(half[0], half[1]), bottom_z=-half[2], top_z=half[2] + 0.012)


def alphabet_soup(name):
  return _can("alphabet_soup", name, 0.029, 0.0375, (0.92, 0.9, 0.84, 1.0), (0.78, 0.1, 0.09, 1.0))


def tomato_sauce(name):
  return _can("tomato_sauce", name, 0.029, 0.0375, (0.72, 0.16, 0.07, 1.0), (0.35, 0.55, 0.2, 1.0))


def cream_cheese(name):
  return _flat_box("cream_cheese", name, (0.0406, 0.0213, 0.0089), (0.62, 0.72, 0.86, 1.0),
                   (0.9, 0.92, 0.95, 1.0))


def butter(name):
  return _flat_box("butter", name, (0.0381, 0.0198, 0.0087), (0.96, 0.86, 0.42, 1.0),
                   (0.9, 0.2, 0.15, 1.0))


def chocolate_pudding(name):
  return _flat_box("chocolate_pudding", name, (0.0401, 0.0232, 0.0137), (0.42, 0.23, 0.11, 1.0),
                   (0.9, 0.8, 0.3, 1.0))


def milk(name):
  return _carton("milk", name, (0.02625, 0.02625, 0.0625), (0.95, 0.95, 0.94, 1.0),
                 (0.2, 0.35, 0.8, 1.0))


def orange_juice(name):
  return _carton("orange_juice", name, (0.02625, 0.02625, 0.0625), (0.98, 0.6, 0.12, 1.0),
                 (0.15, 0.55, 0.2, 1.0))


def ketchup(name):
  return _bottle_upright("ketchup", name, (0.017, 0.028, 0.048), (0.011, 0.018, 0.025),
                         (0.82, 0.06, 0.04, 1.0), (0.95, 0.95, 0.93, 1.0))


def bbq_sauce(name):
  return _bottle_lying("bbq_sauce", name, (0.0235, 0.0145, 0.033), (0.0134, 0.013, 0.02),
                       (0.33, 0.11, 0.05, 1.0), (0.12, 0.1, 0.08, 1.0))


def salad_dressing(name):
  return _bottle_upright("salad_dressing", name, (0.0173, 0.021, 0.05), (0.0125, 0.0128, 0.023),
                         (0.86, 0.8, 0.55, 1.0), (0.2, 0.5, 0.22, 1.0))


def basket(name: str) -> ObjectModel:
  """Wicker basket, 0.15 x 0.14 x 0.15 m, density 100, with LIBERO's contain_region site.

  `contain_region` has half-size (0.061, 0.061, 0.069) and sits 0.072 m above the origin
  (libero.md section 3); the origin is at the bottom.
  """
  wicker = (0.62, 0.45, 0.25, 1.0)
  wx, wy, t, h = 0.076, 0.072, 0.0067, 0.075
  # Walls stand on the bottom plate and are in the "body" layer: they meet the object put in the
  # basket and the gripper, never the floor.
  zb = 0.017
  hw = h - zb / 2
  geoms = (
    box((wx, wy, zb / 2), (0, 0, zb / 2), wicker),
    box((t, wy, hw), (wx - t, 0, zb + hw), wicker, layer="body"),
    box((t, wy, hw), (-(wx - t), 0, zb + hw), wicker, layer="body"),
    box((wx - 2 * t, t, hw), (0, wy - t, zb + hw), wicker, layer="body"),
    box((wx - 2 * t, t, hw), (0, -(wy - t), zb + hw), wicker, layer="body"),
  )
  sites = (Site("contain_region", (0, 0, 0.07185), (0.06108, 0.06108, 0.06949)),)
  return ObjectModel("basket", name, movable=True, geoms=geoms, sites=sites, mass=_mass(geoms),
                     contact_priority=PINCH_PRIORITY,
                     radius=math.hypot(wx, wy), bottom_z=0.0, top_z=2 * h)
