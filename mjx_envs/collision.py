"""Collision categories shared by every scene: who may touch whom.

MJX-JAX allocates contact slots statically for every geom pair that *could* collide, so the pair
count, not the body count, sets the cost of a physics step (`shared/specs/mjx.md` section 2).
Every geom in a scene gets one of the categories below, set explicitly with `apply`, and the
category decides its `contype` / `conaffinity` bits.

MuJoCo lets two geoms collide when `(contype1 & conaffinity2) | (contype2 & conaffinity1)` is
non-zero. Each category sets `contype` to its own bit and `conaffinity` to the bits of the
categories it should meet. The table below is symmetric, so both halves of that test agree:

| category | meets                  | typical geoms                                             |
|----------|------------------------|-----------------------------------------------------------|
| STATIC   | OBJECT, GRIPPER        | table top, the floor arena's floor, fixtures              |
| FLOOR    | OBJECT                 | the floor under a table (the robot cannot reach it)       |
| OBJECT   | all but VISUAL         | free objects (bowls, plates, cans, basket, ...)           |
| GRIPPER  | OBJECT, STATIC         | the hand capsule and the two capsule finger pads          |
| ARM      | OBJECT                 | optional forearm / wrist capsules                         |
| VISUAL   | nothing                | rendered-only geoms (contype = conaffinity = 0)           |

Static geoms never meet other static geoms, and the robot never meets itself. Geom groups follow the
renderer contract: groups 0-2 are drawn, group 3 and above are collision-only.

MJX-JAX has no cylinder-box, cylinder-mesh, ellipsoid-box or ellipsoid-mesh collision
(`mjx.put_model` raises). The finger pads and the hand are capsules (MJX's box-box routine returned
duplicate contact points against box-shaped objects, which injected energy and ejected objects), so
anything the gripper may touch must be a box, sphere or capsule; cylinders are fine for VISUAL geoms
and for pairs with planes, spheres, capsules and cylinders.
"""

from __future__ import annotations

import enum
from typing import Iterator

import mujoco


class Category(enum.Enum):
  """Collision category of a geom (see the module docstring for the pair table)."""

  VISUAL = "visual"
  STATIC = "static"
  FLOOR = "floor"
  OBJECT = "object"
  GRIPPER = "gripper"
  ARM = "arm"


# One bit per colliding category. Bit 0 (value 1) is MuJoCo's default contype/conaffinity and stays
# unused: a geom that `apply` never saw keeps (1, 1), meets no categorised geom, and
# `check_categories` reports it.
STATIC = 1 << 1
OBJECT = 1 << 2
GRIPPER = 1 << 3
ARM = 1 << 4
FLOOR = 1 << 5

_BITS: dict[Category, tuple[int, int]] = {
  Category.VISUAL: (0, 0),
  Category.STATIC: (STATIC, OBJECT | GRIPPER),
  Category.FLOOR: (FLOOR, OBJECT),
  Category.OBJECT: (OBJECT, OBJECT | STATIC | FLOOR | GRIPPER | ARM),
  Category.GRIPPER: (GRIPPER, OBJECT | STATIC),
  Category.ARM: (ARM, OBJECT),
}

# Geom groups: 0-2 are rendered, 3+ are collision-only (renderer contract).
GROUP_VISIBLE = 0
GROUP_ROBOT_VISUAL = 1
GROUP_COLLISION_ONLY = 3


def bits(category: Category) -> tuple[int, int]:
  """Returns `(contype, conaffinity)` for a category."""
  return _BITS[category]


def apply(geom: mujoco.MjsGeom, category: Category) -> mujoco.MjsGeom:
  """Sets `contype` / `conaffinity` of an MjSpec geom from its category.

  Args:
    geom: a geom of a `mujoco.MjSpec` (before compilation).
    category: its collision category.

  Returns:
    The same geom, for chaining.
  """
  geom.contype, geom.conaffinity = _BITS[category]
  return geom


def category_of(contype: int, conaffinity: int) -> Category | None:
  """Inverse of `bits`; None when the bits match no category (a geom nobody categorised)."""
  for category, pair in _BITS.items():
    if pair == (int(contype), int(conaffinity)):
      return category
  return None


def check_categories(model: mujoco.MjModel) -> None:
  """Raises if any geom of a compiled model carries bits that match no category.

  MuJoCo's default bits (1, 1) are not a category, so a geom added without `apply` is reported.

  Raises:
    ValueError: naming every offending geom and its bits.
  """
  bad = []
  for g in range(model.ngeom):
    if category_of(model.geom_contype[g], model.geom_conaffinity[g]) is None:
      name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"<geom {g}>"
      bits_ = f"contype={model.geom_contype[g]}, conaffinity={model.geom_conaffinity[g]}"
      bad.append(f"{name} ({bits_})")
  if bad:
    raise ValueError(
      "geoms without a collision category (use mjx_envs.collision.apply): " + ", ".join(bad)
    )


def candidate_pairs(model: mujoco.MjModel) -> Iterator[tuple[int, int]]:
  """Yields the geom pairs MuJoCo's broadphase filters would let collide.

  Mirrors MuJoCo's rules: explicit `<pair>`s, then every two geoms on different weld groups, not
  parent and child (unless filterparent is disabled or one is the world), not excluded, and with
  matching contype/conaffinity bits. This is the set MJX-JAX allocates contact slots for.

  Args:
    model: a compiled model.

  Yields:
    `(geom1, geom2)` ids with geom1 < geom2 for the implicit pairs.
  """
  seen = set()
  for i in range(model.npair):
    pair = (int(model.pair_geom1[i]), int(model.pair_geom2[i]))
    seen.add(tuple(sorted(pair)))
    yield pair
  excluded = set(int(s) for s in model.exclude_signature)
  filterparent = not (model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
  weld = model.body_weldid
  for g1 in range(model.ngeom):
    for g2 in range(g1 + 1, model.ngeom):
      t1, c1 = model.geom_contype[g1], model.geom_conaffinity[g1]
      t2, c2 = model.geom_contype[g2], model.geom_conaffinity[g2]
      if not ((t1 & c2) | (t2 & c1)):
        continue
      b1, b2 = sorted((int(model.geom_bodyid[g1]), int(model.geom_bodyid[g2])))
      if (b1 << 16) + b2 in excluded:
        continue
      w1, w2 = weld[b1], weld[b2]
      if w1 == w2:
        continue
      w1p, w2p = weld[model.body_parentid[w1]], weld[model.body_parentid[w2]]
      if filterparent and w1 != 0 and w2 != 0 and (w1 == w2p or w2 == w1p):
        continue
      plane = mujoco.mjtGeom.mjGEOM_PLANE
      if model.geom_type[g1] == plane and model.geom_type[g2] == plane:
        continue
      if (g1, g2) not in seen:
        yield g1, g2


def describe_pairs(model: mujoco.MjModel) -> list[str]:
  """Human-readable `geomA-geomB` names of `candidate_pairs`, for reports and error messages."""
  name = lambda g: mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"<geom {g}>"
  return [f"{name(a)}-{name(b)}" for a, b in candidate_pairs(model)]
