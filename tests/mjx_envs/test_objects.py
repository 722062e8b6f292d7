"""LIBERO objects as primitive compounds: geometry, masses, sites, registry errors, stability."""

import math

import mujoco
import numpy as np
import pytest

from mjx_envs import collision
from mjx_envs.objects import (
  OBJECT_TYPES,
  UnknownObjectTypeError,
  make_object,
  require_types,
)
from mjx_envs.objects.base import FRICTION, Geom, ObjectModel

_COLLIDING = {int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_SPHERE),
              int(mujoco.mjtGeom.mjGEOM_CAPSULE)}
HOPE = ["alphabet_soup", "tomato_sauce", "cream_cheese", "butter", "chocolate_pudding", "milk",
        "orange_juice", "ketchup", "bbq_sauce", "salad_dressing", "cookies"]


def _alone(type_name, pos=(0.0, 0.0, 0.3)):
  """One object over a floor plane (category STATIC), compiled."""
  spec = mujoco.MjSpec()
  floor = spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.1])
  collision.apply(floor, collision.Category.STATIC)
  model = make_object(type_name, f"{type_name}_1")
  model.add_to(spec, pos)
  return model, spec.compile()


@pytest.mark.parametrize("type_name", sorted(OBJECT_TYPES))
def test_every_type_compiles_with_safe_collision_geometry(type_name):
  model, m = _alone(type_name)
  collision.check_categories(m)  # every geom carries a category
  root = m.body(model.name).id
  geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0]
  assert all(_root_of(m, m.geom_bodyid[g]) == root for g in geoms)
  colliding = [g for g in geoms if m.geom_contype[g] or m.geom_conaffinity[g]]
  assert colliding, "an object needs collision geoms"
  for g in colliding:
    # MJX-JAX has no cylinder-box pair and the finger pads are boxes.
    assert int(m.geom_type[g]) in _COLLIDING, mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
    np.testing.assert_allclose(m.geom_friction[g], FRICTION)
  for g in geoms:
    cat = collision.category_of(m.geom_contype[g], m.geom_conaffinity[g])
    expected = collision.Category.OBJECT if model.movable else collision.Category.STATIC
    assert cat in (expected, collision.Category.VISUAL)
    if cat == collision.Category.VISUAL:
      assert m.geom_group[g] == collision.GROUP_VISIBLE  # render-only geoms are drawn
  assert any(m.geom_group[g] <= 2 for g in geoms), "something must render"
  # A few primitives per object keeps MJX's pair count low.
  assert len(colliding) <= 6


def _root_of(m, body):
  while m.body_parentid[body] != 0:
    body = m.body_parentid[body]
  return body


def test_masses_follow_libero():
  # Observed LIBERO masses (libero.md section 4); tolerance: float round-off only.
  for type_name, mass in (("plate", 0.030), ("akita_black_bowl", 0.058)):
    model, m = _alone(type_name)
    assert m.body_subtreemass[m.body(model.name).id] == pytest.approx(mass, rel=1e-9)
  # HOPE objects: density 100 over the collision volume, with the 0.1 kg floor (every one of them
  # is lighter than that at density 100; see mjx_envs.objects.groceries._mass for why).
  for type_name in HOPE:
    model, m = _alone(type_name)
    volume = sum(g.volume() for g in model.geoms if g.collide)
    assert 100.0 * volume < 0.1
    assert m.body_subtreemass[m.body(model.name).id] == pytest.approx(0.1, rel=1e-9)
  model, m = _alone("basket")  # heavier than the floor: LIBERO's density stands
  volume = sum(g.volume() for g in model.geoms if g.collide)
  assert m.body_subtreemass[m.body(model.name).id] == pytest.approx(100.0 * volume, rel=1e-9)


def test_predicate_sites():
  cab = make_object("wooden_cabinet", "wooden_cabinet_1")
  assert set(cab.site_names) == {f"wooden_cabinet_1_{s}" for s in (
    "top_side", "top_region", "middle_region", "bottom_region")}
  levels = ("top", "middle", "bottom")
  assert cab.joint_names == tuple(f"wooden_cabinet_1_{lvl}_level" for lvl in levels)
  stove = make_object("flat_stove", "flat_stove_1")
  assert stove.site_names == ("flat_stove_1_cook_region",)
  _, m = _alone("basket")
  sid = m.site("basket_1_contain_region").id
  # libero.md section 3: half-size (0.061, 0.061, 0.069), centred 0.072 m above the origin.
  np.testing.assert_allclose(m.site_size[sid], (0.061, 0.061, 0.069), atol=1e-3)
  np.testing.assert_allclose(m.site_pos[sid], (0, 0, 0.072), atol=1e-3)


def test_cabinet_drawers_slide_with_libero_limits():
  _, m = _alone("wooden_cabinet")
  for level in ("top", "middle", "bottom"):
    j = m.joint(f"wooden_cabinet_1_{level}_level")
    assert j.type == mujoco.mjtJoint.mjJNT_SLIDE
    np.testing.assert_allclose(m.jnt_range[j.id], (-0.16, 0.01))
  # Fixtures are mocap bodies so their pose can differ per world without recompiling.
  assert m.body_mocapid[m.body("wooden_cabinet_1").id] >= 0


def test_unknown_types_are_all_listed():
  with pytest.raises(UnknownObjectTypeError) as e:
    require_types(["plate", "wooden_tray", "akita_black_bowl", "white_bowl"], "scene.bddl")
  msg = str(e.value)
  assert e.value.missing == ["white_bowl", "wooden_tray"]
  assert "wooden_tray" in msg and "white_bowl" in msg and msg.startswith("scene.bddl")
  assert "plate" in msg  # the known types are listed too
  with pytest.raises(UnknownObjectTypeError, match="nope"):
    make_object("nope", "nope_1")
  require_types(["table", "floor", "basket"])  # arena fixtures are known


def test_colliding_cylinders_are_rejected():
  with pytest.raises(ValueError, match="cylinder"):
    Geom("cylinder", (0.03, 0.05), (0, 0, 0), (1, 0, 0, 1))
  with pytest.raises(ValueError, match="positive mass"):
    ObjectModel("x", "x_1", True, (Geom("box", (0.01,) * 3, (0, 0, 0), (1, 1, 1, 1)),))


@pytest.mark.parametrize("type_name", sorted(
  t for t in OBJECT_TYPES if make_object(t, "probe").movable))
def test_movable_objects_rest_upright_on_a_plane(type_name):
  """Dropped 1 cm onto a plane, each object settles in its stable pose within 1 s."""
  model = make_object(type_name, f"{type_name}_1")
  z0 = -model.bottom_z + 0.01
  _, m = _alone(type_name, pos=(0.0, 0.0, z0))
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  for _ in range(500):
    mujoco.mj_step(m, d)
  q = d.qpos[:7]
  # Rests on the plane: origin at -bottom_z (2 mm for contact softness), still, not tipped.
  assert q[2] == pytest.approx(-model.bottom_z, abs=2e-3)
  assert np.abs(d.qvel[:6]).max() < 1e-2
  tilt = 2 * math.degrees(math.acos(min(1.0, abs(q[3]))))
  assert tilt < 1.0
