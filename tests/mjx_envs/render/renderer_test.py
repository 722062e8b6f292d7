"""Renderer: image geometry, colours, depth, shadows, visibility, batching, C cross-checks."""

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
import numpy as np
import pytest

from mjx_envs.render import Renderer

POSE_KEYS = ("geom_xpos", "geom_xmat", "cam_xpos", "cam_xmat")
# Odd sizes put a pixel centre exactly on the optical axis; H != W catches transposed axes.
H, W = 21, 29


def _model(body: str, light: str = '<light directional="true" dir="0 0 -1"/>'):
  # No collisions: rendering needs none, and mjx.put_model rejects cylinder-box pairs.
  xml = f"""<mujoco><visual><headlight ambient="0.1 0.1 0.1" diffuse="0.4 0.4 0.4"/></visual>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>{light}{body}</worldbody></mujoco>"""
  model = mujoco.MjModel.from_xml_string(xml)
  data = mujoco.MjData(model)
  mujoco.mj_forward(model, data)
  return model, data


def _render(renderer, data):
  fn = jax.jit(renderer.render)
  out = fn(data.geom_xpos, data.geom_xmat, data.cam_xpos, data.cam_xmat)
  return {k: np.asarray(v) for k, v in out.items()}


def _pixel(renderer, cam, world_point, model, data):
  """Row/column of the pixel whose centre ray passes nearest to a world point."""
  cid = model.camera(renderer.camera_names[cam]).id
  u = data.cam_xmat[cid].reshape(3, 3).T @ (np.asarray(world_point) - data.cam_xpos[cid])
  x, y = u[0] / -u[2], u[1] / -u[2]
  col = int(np.argmin(np.abs(renderer._xs[cam] - x)))
  row = int(np.argmin(np.abs(renderer._ys[cam] - y)))
  return row, col


# A camera 2 m above the origin looking straight down: camera +x = world +x, +y = world +y.
TOP_CAM = '<camera name="top" pos="0 0 2" fovy="60"/>'


def test_shapes_dtypes_and_upright_orientation():
  """[C, H, W(, 3)] outputs; a box at world (-x, +y) lands in the top-left quadrant."""
  model, data = _model(
    TOP_CAM
    + '<camera name="side" pos="2 0 0.5" xyaxes="0 1 0 0 0 1" fovy="45"/>'
    + '<geom name="ul" type="box" size=".1 .1 .1" pos="-.4 .3 .5" rgba="0 1 0 1"/>'
  )
  renderer = Renderer(model, ("top", "side"), H, W)
  out = _render(renderer, data)
  assert out["rgb"].shape == (2, H, W, 3) and out["rgb"].dtype == np.uint8
  assert out["depth"].shape == (2, H, W) and out["depth"].dtype == np.float32
  assert out["segmentation"].shape == (2, H, W) and out["segmentation"].dtype == np.int32
  rows, cols = np.nonzero(out["segmentation"][0] == model.geom("ul").id)
  assert rows.size > 0
  assert rows.max() < H // 2 and cols.max() < W // 2
  # The side camera looks along -x with its +x axis = world +y: the box is right of centre.
  rows, cols = np.nonzero(out["segmentation"][1] == model.geom("ul").id)
  assert cols.min() > W // 2


def test_known_colour_and_id_at_image_centre():
  """A red box straight ahead fills the centre pixel with the exact shaded colour.

  The light shines along the view direction and the face is square to the camera, so both cosines
  are 1: colour = round(255 * base * (ambient + headlight + diffuse)) exactly (uint8 rounding).
  """
  model, data = _model(
    '<camera name="c" pos="1 0 0.3" xyaxes="0 1 0 0 0 1" fovy="40"/>'
    '<geom name="red" type="box" size=".1 .2 .2" pos="0 0 0.3" rgba="0.8 0.1 0.1 1"/>',
    light='<light directional="true" dir="-1 0 0"/>',
  )
  renderer = Renderer(model, ("c",), H, W, ambient=(0.2,) * 3, headlight=(0.3,) * 3,
                      light_diffuse=(0.4,) * 3)
  out = _render(renderer, data)
  centre = (H // 2, W // 2)
  assert out["segmentation"][0][centre] == model.geom("red").id
  expected = np.round(255 * np.array([0.8, 0.1, 0.1]) * 0.9)
  np.testing.assert_array_equal(out["rgb"][0][centre], expected)
  assert out["depth"][0][centre] == pytest.approx(0.9, abs=1e-5)  # camera x=1, face at x=0.1
  # Background pixels get the background colour and id -1.
  assert out["segmentation"][0][0, 0] == -1
  np.testing.assert_array_equal(out["rgb"][0][0, 0], np.round(255 * np.array([0.52, 0.62, 0.72])))


def test_plane_depth_is_analytic():
  """Camera-z depth of a plane: constant height for a straight-down camera; closed form tilted.

  For the tilted camera, pixel ray u = (x, y, -1) in camera frame, world direction w = Q u, plane
  z = 0 hit at t = -h / w_z, and depth = t since u_z = -1. Tolerance 1e-5 relative (float32).
  """
  model, data = _model(
    '<geom type="plane" size="0 0 1" rgba=".5 .5 .5 1"/>' + TOP_CAM.replace("0 0 2", "0 0 1.3")
    + '<camera name="tilt" pos="0.2 -0.1 1.1" euler="25 -10 30" fovy="50"/>'
  )
  renderer = Renderer(model, ("top", "tilt"), H, W)
  depth = _render(renderer, data)["depth"]
  np.testing.assert_allclose(depth[0], 1.3, rtol=1e-5)
  cid = model.camera("tilt").id
  q = data.cam_xmat[cid].reshape(3, 3)
  u = np.stack(np.broadcast_arrays(renderer._xs[1][None, :], renderer._ys[1][:, None], -1.0), -1)
  w_z = u @ q[2]
  expected = np.where(w_z < 0, -data.cam_xpos[cid][2] / w_z, np.inf)
  assert np.isfinite(expected).mean() > 0.5
  np.testing.assert_allclose(depth[1], expected, rtol=1e-5)
  # Along-ray distance = camera-z depth x |u|.
  along = _render(Renderer(model, ("top", "tilt"), H, W, depth_along_ray=True), data)["depth"]
  np.testing.assert_allclose(along[1], expected * np.linalg.norm(u, axis=-1), rtol=1e-5)


SHADOW_SCENE = (
  '<geom name="floor" type="plane" size="0 0 1" rgba=".8 .8 .8 1"/>' + TOP_CAM.replace("60", "70")
  + '<geom name="static" type="box" size=".15 .15 .02" pos="-.6 .5 .5" rgba="0 0 1 1"/>'
  + '<body name="mover" pos=".0 .0 .5"><freejoint/>'
  '<geom type="box" size=".15 .15 .02" rgba="0 0 1 1"/></body>'
)


@pytest.fixture(scope="module")
def shadow_scene():
  # Light travels along +x and down: a caster at height 0.5 shadows the floor 0.5 m further +x.
  return _model(SHADOW_SCENE, light='<light directional="true" dir="1 0 -1"/>')


@pytest.mark.parametrize("casters", ["all", "dynamic"])
def test_shadowed_pixel_is_darker_than_lit(shadow_scene, casters):
  """Floor under a caster's shadow is darker than open floor; off = no difference.

  The headlight is off so that lit floor has one exact colour (ambient + diffuse cos, both
  constant on a plane under a directional light); a shadow removes the diffuse term (~95 levels).
  """
  model, data = shadow_scene
  floor = model.geom("floor").id
  kw = dict(headlight=(0, 0, 0))
  renderer = Renderer(model, ("top",), 41, 41, shadows=True, shadow_casters=casters, **kw)
  flat = Renderer(model, ("top",), 41, 41, shadows=False, **kw)
  out = _render(renderer, data)
  rgb, seg = out["rgb"][0].astype(int), out["segmentation"][0]
  rgb_flat = _render(flat, data)["rgb"][0].astype(int)
  in_mover_shadow = _pixel(renderer, 0, (0.5, 0.0, 0.0), model, data)
  in_static_shadow = _pixel(renderer, 0, (-0.1, 0.5, 0.0), model, data)
  open_floor = _pixel(renderer, 0, (-0.5, -0.5, 0.0), model, data)
  for px in (in_mover_shadow, in_static_shadow, open_floor):
    assert seg[px] == floor
  assert rgb[in_mover_shadow].sum() < rgb[open_floor].sum() - 60
  np.testing.assert_array_equal(rgb_flat[in_mover_shadow], rgb_flat[open_floor])
  np.testing.assert_array_equal(rgb[open_floor], rgb_flat[open_floor])
  # "dynamic": the box welded to the world casts no shadow; "all": it does.
  if casters == "dynamic":
    np.testing.assert_array_equal(rgb[in_static_shadow], rgb[open_floor])
  else:
    assert rgb[in_static_shadow].sum() < rgb[open_floor].sum() - 60


def test_invisible_geoms_are_not_drawn():
  """Group-3 and alpha-0 geoms in front of the camera are skipped; the box behind shows."""
  model, data = _model(
    TOP_CAM
    + '<geom name="hidden_group" type="box" size=".5 .5 .01" pos="0 0 1.5" group="3"/>'
    + '<geom name="hidden_alpha" type="sphere" size=".3" pos="0 0 1.2" rgba="1 1 1 0"/>'
    + '<geom name="target" type="box" size=".2 .2 .2" pos="0 0 .2" rgba="1 0 0 1"/>'
    + '<site name="s" pos="0 0 1" size=".3" rgba="0 1 0 1"/>'
  )
  renderer = Renderer(model, ("top",), H, W)
  out = _render(renderer, data)
  assert out["segmentation"][0][H // 2, W // 2] == model.geom("target").id
  assert out["depth"][0][H // 2, W // 2] == pytest.approx(1.6, abs=1e-5)
  assert set(np.unique(out["segmentation"])) == {-1, model.geom("target").id}
  # Asking for group 3 draws the hidden plate in front.
  seen = _render(Renderer(model, ("top",), H, W, geom_groups=(0, 3)), data)["segmentation"]
  assert seen[0][H // 2, W // 2] == model.geom("hidden_group").id


def test_camera_inside_a_geom_sees_through_it():
  """Back faces are culled (MuJoCo's renderer default): from inside a sphere the camera sees the
  box beyond it; with culling off it sees the sphere's inside at the exit distance (mj_ray)."""
  model, data = _model(
    TOP_CAM
    + '<geom name="shell" type="sphere" size=".3" pos="0 0 2" rgba="0 1 0 1"/>'
    + '<geom name="target" type="box" size=".2 .2 .2" pos="0 0 .2" rgba="1 0 0 1"/>'
  )
  centre = (H // 2, W // 2)
  culled = _render(Renderer(model, ("top",), H, W), data)
  assert culled["segmentation"][0][centre] == model.geom("target").id
  inside = _render(Renderer(model, ("top",), H, W, cull_back_faces=False), data)
  assert inside["segmentation"][0][centre] == model.geom("shell").id
  assert inside["depth"][0][centre] == pytest.approx(0.3, abs=1e-5)


MIXED_SCENE = """
<geom name="floor" type="plane" size="0 0 1" rgba=".6 .6 .5 1"/>
<geom type="box" size=".3 .4 .02" pos=".1 0 .4" euler="5 -8 20" rgba=".6 .4 .2 1"/>
<geom type="sphere" size=".08" pos="-.1 .2 .5" rgba="1 0 0 1"/>
<geom type="capsule" size=".05 .12" pos=".2 -.2 .5" euler="70 10 0" rgba="0 1 0 1"/>
<geom type="cylinder" size=".07 .06" pos="-.2 -.15 .48" euler="0 35 0" rgba="0 0 1 1"/>
<geom type="ellipsoid" size=".1 .05 .04" pos=".25 .2 .47" euler="0 0 40" rgba="1 1 0 1"/>
<geom type="cylinder" size=".2 .01" pos="-.3 .3 .1" rgba="1 0 1 1"/>
<body name="arm" pos="0 0 1.2"><joint name="hinge" type="hinge" axis="0 1 0"/>
  <geom type="capsule" fromto="0 0 0 .3 0 -.2" size=".04" rgba=".9 .9 .9 1"/>
  <body pos=".3 0 -.2"><geom type="box" size=".03 .06 .03" rgba=".2 .2 .2 1"/>
    <camera name="wrist" pos=".05 0 0" euler="0 -30 90" fovy="75"/></body></body>
<camera name="agent" pos="1.2 0 1.3" xyaxes="0 1 0 -.6 0 .8" fovy="45"/>
"""


@pytest.fixture(scope="module")
def mixed():
  model, data = _model(MIXED_SCENE)
  data.qpos[0] = 0.4
  mujoco.mj_forward(model, data)
  renderer = Renderer(model, ("agent", "wrist"), H, W, plane_checker=0.1)
  fn = jax.jit(renderer.render)
  return model, data, renderer, fn


def test_segmentation_and_depth_match_mj_ray(mixed):
  """Every pixel's geom id and ray distance against C `mj_ray` (float64, has cylinders).

  Up to 1% of pixels may disagree on the id (silhouette edges where float32 and float64 round
  differently; 0 observed); distances agree to 5e-5 m where the ids agree.
  """
  model, data, renderer, fn = mixed
  out = fn(data.geom_xpos, data.geom_xmat, data.cam_xpos, data.cam_xmat)
  seg, depth = np.asarray(out["segmentation"]), np.asarray(out["depth"])
  groups = np.array([1, 1, 1, 0, 0, 0], np.uint8)
  geomid = np.zeros(1, np.int32)
  ref_id = np.empty_like(seg)
  ref_dist = np.empty(seg.shape)
  for c, name in enumerate(renderer.camera_names):
    cid = model.camera(name).id
    rot, pos = data.cam_xmat[cid].reshape(3, 3), data.cam_xpos[cid]
    for i in range(H):
      for j in range(W):
        u = np.array([renderer._xs[c, j], renderer._ys[c, i], -1.0])
        vec = rot @ u / np.linalg.norm(u)
        ref_dist[c, i, j] = mujoco.mj_ray(model, data, pos, vec, groups, 1, -1, geomid)
        ref_id[c, i, j] = geomid[0]
  assert len(np.unique(ref_id)) >= 7  # most geom types are actually in view
  same = seg == ref_id
  assert same.mean() >= 0.99
  hit = same & (ref_id >= 0)
  norm = np.sqrt(renderer._xs[:, None, :] ** 2 + renderer._ys[:, :, None] ** 2 + 1.0)
  np.testing.assert_allclose((depth * norm)[hit], ref_dist[hit], atol=5e-5)


def test_vmap_over_worlds_equals_single_renders(mixed):
  """jit(vmap(render)) over 4 worlds (different arm angles) == 4 jit single renders."""
  model, data, renderer, fn = mixed
  worlds = []
  for angle in (-0.5, 0.0, 0.3, 0.9):
    data.qpos[0] = angle
    mujoco.mj_forward(model, data)
    worlds.append([np.array(getattr(data, k)) for k in POSE_KEYS])
  batch = [np.stack(a) for a in zip(*worlds)]
  out = jax.jit(jax.vmap(renderer.render))(*batch)
  singles = [fn(*w) for w in worlds]
  assert len({np.asarray(s["rgb"][1]).tobytes() for s in singles}) == 4  # worlds really differ
  for b, single in enumerate(singles):
    np.testing.assert_array_equal(out["segmentation"][b], single["segmentation"])
    np.testing.assert_array_equal(out["rgb"][b], single["rgb"])
    np.testing.assert_allclose(out["depth"][b], single["depth"], rtol=1e-6)


def test_render_data_on_mjx_data(mixed):
  """`render_data` takes an `mjx.Data` after `mjx.kinematics` + `mjx.camlight` and agrees with
  rendering MuJoCo C poses (float32 kinematics: same ids on >= 99% of pixels, depth to 1e-4)."""
  model, data, renderer, fn = mixed
  data.qpos[0] = 0.4
  mujoco.mj_forward(model, data)
  mx = mjx.put_model(model)
  dx = mjx.make_data(model).replace(qpos=jnp.asarray(data.qpos, jnp.float32))

  @jax.jit
  def go(dx):
    dx = mjx.kinematics(mx, dx)
    return renderer.render_data(mjx.camlight(mx, dx))

  got, ref = go(dx), fn(data.geom_xpos, data.geom_xmat, data.cam_xpos, data.cam_xmat)
  assert (np.asarray(got["segmentation"]) == np.asarray(ref["segmentation"])).mean() >= 0.99
  same = np.asarray(got["segmentation"]) == np.asarray(ref["segmentation"])
  got_depth, ref_depth = np.asarray(got["depth"])[same], np.asarray(ref["depth"])[same]
  np.testing.assert_allclose(got_depth, ref_depth, atol=1e-4)


def test_options_do_not_change_the_image(mixed):
  """row_chunks, reduction and geom_layout are speed/memory knobs only: same image and ids.

  Depth may differ by float32 rounding (XLA contracts multiply-adds differently per program;
  2e-6 relative observed), so it gets rtol 1e-5.
  """
  model, data, renderer, fn = mixed
  args = (data.geom_xpos, data.geom_xmat, data.cam_xpos, data.cam_xmat)
  ref = fn(*args)
  variants = (
    {"row_chunks": 3},
    {"reduction": "min_argmin"},
    {"geom_layout": "major"},
    {"geom_layout": "major", "reduction": "min_argmin", "row_chunks": 7},
  )
  for kwargs in variants:
    other = Renderer(model, ("agent", "wrist"), H, W, plane_checker=0.1, **kwargs)
    out = jax.jit(other.render)(*args)
    for key in ("rgb", "segmentation"):
      np.testing.assert_array_equal(out[key], ref[key], err_msg=f"{kwargs} {key}")
    np.testing.assert_allclose(out["depth"], ref["depth"], rtol=1e-5)


def test_checker_floor_alternates():
  """With plane_checker the floor shows exactly two colours, without it one.

  Light straight down and no headlight make the shading of a flat floor constant, so colours can
  differ only by the checker factor.
  """
  model, data = _model('<geom name="floor" type="plane" size="0 0 1" rgba=".6 .6 .5 1"/>'
                       + TOP_CAM.replace("0 0 2", ".3 -.2 .5"))
  for checker, shades in ((0.05, 2), (0.0, 1)):
    r = Renderer(model, ("top",), 31, 31, shadows=False, plane_checker=checker, headlight=(0, 0, 0))
    out = _render(r, data)
    assert (out["segmentation"][0] == model.geom("floor").id).all()
    assert len(np.unique(out["rgb"][0].reshape(-1, 3), axis=0)) == shades


@pytest.mark.parametrize("layout", ["minor", "major"])
def test_no_pixels_x_geoms_temporary(layout):
  """Compiled temp memory stays per-pixel, far below one [B, C, H, W, G] float32 tensor.

  100 boxes, 8 worlds at 32x32 with shadows: one materialised intersection tensor would be 400 B
  per pixel; the fused reductions leave only per-pixel buffers (~63 B per pixel measured on CPU).
  """
  boxes = "".join(
    f'<geom type="box" size=".02 .02 .02" pos="{x:.2f} {y:.2f} .3" rgba="1 0 0 1"/>'
    for x in np.linspace(-0.5, 0.5, 10)
    for y in np.linspace(-0.5, 0.5, 10)
  )
  model, data = _model(TOP_CAM + boxes)
  renderer = Renderer(model, ("top",), 32, 32, shadows=True, geom_layout=layout)
  batch = [
    np.broadcast_to(np.array(getattr(data, k)), (8,) + np.shape(getattr(data, k)))
    for k in POSE_KEYS
  ]
  compiled = jax.jit(jax.vmap(renderer.render)).lower(*batch).compile()
  per_pixel = compiled.memory_analysis().temp_size_in_bytes / (8 * 32 * 32)
  assert per_pixel < 100 * 4 / 3, per_pixel


def test_bad_inputs_raise_clear_errors():
  model, data = _model(TOP_CAM + '<geom type="box" size=".1 .1 .1"/>')
  with pytest.raises(ValueError, match="camera 'nope' not in the model.*'top'"):
    Renderer(model, ("nope",), H, W)
  with pytest.raises(ValueError, match="row_chunks=4 must .* divide height=21"):
    Renderer(model, ("top",), H, W, row_chunks=4)
  renderer = Renderer(model, ("top",), H, W)
  with pytest.raises(ValueError, match=r"geom_xpos has shape \(2, 3\), expected \(1, 3\)"):
    renderer.render(np.zeros((2, 3)), data.geom_xmat, data.cam_xpos, data.cam_xmat)
  spec = mujoco.MjSpec.from_string(
    "<mujoco><asset><mesh name='tet' vertex='0 0 0 1 0 0 0 1 0 0 0 1'/></asset><worldbody>"
    "<geom name='blob' type='mesh' mesh='tet'/><camera name='top' pos='0 0 2'/>"
    "</worldbody></mujoco>"
  )
  with pytest.raises(ValueError, match="geom 'blob' .* is a mjGEOM_MESH"):
    Renderer(spec.compile(), ("top",), H, W)
