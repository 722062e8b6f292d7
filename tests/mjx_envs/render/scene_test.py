"""Static render tables: drawn geoms, grouping, colours, casters, light and camera checks."""

import mujoco
import numpy as np
import pytest

from mjx_envs.render import build_scene_tables
from mjx_envs.render import intersect

SCENE = """<mujoco>
  <asset><material name="blue" rgba="0 0 1 1"/></asset>
  <worldbody>
    {light}
    <camera name="cam" pos="0 0 2"/>
    <geom name="floor" type="plane" size="0 0 1"/>
    <geom name="box_a" type="box" size=".1 .1 .1" rgba="1 0 0 1"/>
    <geom name="ball" type="sphere" size=".1" material="blue"/>
    <geom name="ghost" type="box" size=".1 .1 .1" group="3"/>
    <geom name="clear" type="sphere" size=".1" rgba="1 1 1 0"/>
    <body name="arm" pos="0 0 1"><joint type="hinge" axis="0 0 1"/>
      <light name="lamp" directional="true" pos="0 0 1" dir="1 0 0"/>
      <geom name="box_b" type="box" size=".1 .1 .1" rgba="0 1 0 1"/>
      <geom name="link" type="capsule" size=".05 .1" rgba="0 1 0 1"/>
    </body>
  </worldbody></mujoco>"""


def _model(light=""):
  return mujoco.MjModel.from_xml_string(SCENE.format(light=light))


def test_drawn_geoms_grouped_by_type_with_colours():
  model = _model()
  t = build_scene_tables(model, ("cam",))
  names = [model.geom(int(i)).name for i in t.geom_ids]
  # Group-3 and alpha-0 geoms are dropped; the rest are ordered by primitive type.
  assert names == ["floor", "ball", "link", "box_a", "box_b"]
  assert [g.geom_type for g in t.groups] == [
    intersect.PLANE, intersect.SPHERE, intersect.CAPSULE, intersect.BOX
  ]
  np.testing.assert_array_equal(np.concatenate([g.index for g in t.groups]), np.arange(5))
  # A material's colour applies where the geom kept MuJoCo's default rgba.
  np.testing.assert_allclose(t.geom_rgb[names.index("ball")], [0, 0, 1])
  np.testing.assert_allclose(t.geom_rgb[names.index("box_a")], [1, 0, 0])
  np.testing.assert_allclose(t.geom_size[names.index("link")], [0.05, 0.1, 0])


def test_dynamic_casters_exclude_world_welded_geoms():
  model = _model()
  t = build_scene_tables(model, ("cam",), shadow_casters="dynamic")
  casters = sorted(model.geom(int(t.geom_ids[i])).name for g in t.caster_groups for i in g.index)
  assert casters == ["box_b", "link"]


def test_light_direction_comes_from_the_first_active_light_in_world_frame():
  # The body-attached lamp (pointing +x in its body) is the only light: light_dir points back.
  model = _model()
  t = build_scene_tables(model, ("cam",))
  np.testing.assert_allclose(t.light_dir, [-1, 0, 0], atol=1e-6)
  # A world light declared earlier wins; a point light shines from its position to the centre.
  model = _model('<light type="point" pos="0 3 4"/>')
  t = build_scene_tables(model, ("cam",))
  expected = np.array([0, 3, 4]) - model.stat.center
  np.testing.assert_allclose(t.light_dir, expected / np.linalg.norm(expected), atol=1e-6)
  # Headlight terms come from model.vis.headlight (MuJoCo defaults 0.1 / 0.4).
  np.testing.assert_allclose(t.ambient, 0.1, atol=1e-6)
  np.testing.assert_allclose(t.headlight, 0.4, atol=1e-6)


def test_bad_models_and_options_raise():
  model = _model()
  with pytest.raises(ValueError, match="shadow_casters"):
    build_scene_tables(model, ("cam",), shadow_casters="some")
  with pytest.raises(ValueError, match="no visible geoms in groups"):
    build_scene_tables(model, ("cam",), geom_groups=(5,))
  ortho = mujoco.MjModel.from_xml_string(
    '<mujoco><worldbody><camera name="o" projection="orthographic" fovy="1"/>'
    '<geom size=".1"/></worldbody></mujoco>'
  )
  with pytest.raises(ValueError, match="camera 'o': only perspective"):
    build_scene_tables(ortho, ("o",))
