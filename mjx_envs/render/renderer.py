"""A batched ray caster over MuJoCo primitive geoms, in pure JAX.

Contract note: the wave-1 contract left depth as "metres along the ray"; this module returns
camera-z depth by default (a z-buffer, what MuJoCo's renderer and most depth datasets use) and
gives along-ray distance with `Renderer(..., depth_along_ray=True)`.

`Renderer` is built once from a compiled `mujoco.MjModel`; `Renderer.render` is a pure function of
one world's poses and is meant to be wrapped in `jax.jit(jax.vmap(...))` over worlds.

Conventions (MuJoCo's):
- Pinhole cameras look along -z of their frame with +y up; `cam_xmat` maps camera to world. The
  vertical field of view is the camera's `fovy`; the horizontal one follows from `width / height`.
  Ray (row i, column j) goes through the pixel centre, camera-frame direction
  `((2 (j + 0.5) / W - 1) tan(fovy / 2) W / H, (1 - 2 (i + 0.5) / H) tan(fovy / 2), -1)`, so row 0
  is the top of the image (upright) and column 0 is its left.
- `depth` is the distance along the camera's optical axis (camera -z), like a z-buffer in metres
  (or, with `depth_along_ray=True`, the distance from the camera along the pixel's ray); pixels
  that hit nothing get `depth_background` (default `inf`).
- `segmentation` holds the MuJoCo geom id of the surface seen, -1 for background.
- Shading: `rgb = base * (ambient + headlight |cos(n, view)| + diffuse max(cos(n, light), 0) lit)`,
  clipped to [0, 1], with one directional light (the model's first active light, or a default),
  MuJoCo's headlight terms from `model.vis.headlight`, and `lit` = 0 where a shadow ray towards the
  light hits any shadow-casting geom. Geoms are opaque (alpha only decides visibility).

Speed: the cost is pixels x geoms ray-primitive tests, once for primary rays and once more with
shadows. For each primitive type the [cameras, rows, columns, geoms] intersection is written as
one elementwise expression feeding a variadic (distance, index) min-reduction over geoms, so XLA
fuses it into a single reduction kernel and never materialises the [pixels x geoms] tensor (the
tests check the compiled temp memory). Rays are transformed into each geom's frame with 6 FMAs per
(pixel, geom): the camera-to-geom rotation is folded per (camera, geom) outside the pixel loop.
There is no per-geom culling: XLA computes both sides of a select, so a bounding-sphere test can
only add work unless geoms are compacted, which static shapes do not allow cheaply.
"""

from collections.abc import Sequence
import math

import jax
from jax import lax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_envs.render import intersect
from mjx_envs.render.scene import GeomGroup, SceneTables, build_scene_tables


def _take(x: jax.Array, index: np.ndarray) -> jax.Array:
  """`x[..., index]` for a static index; a plain slice when the index is a contiguous run."""
  if index.size and np.array_equal(index, np.arange(index[0], index[0] + index.size)):
    return x[..., int(index[0]) : int(index[0]) + index.size]
  return x[..., index]


def _nearest(t: jax.Array, axis: int, reduction: str) -> tuple[jax.Array, jax.Array]:
  """(min, argmin) of ray distances over the geom axis; ties go to the lower index.

  "variadic" is one (distance, index) reduction that XLA-GPU fuses with the elementwise
  intersection producing `t`, so `t` is never written to memory. "min_argmin" is two plain
  reductions (XLA may then materialise `t` or compute it twice); kept as a benchmark option.
  """
  axis = axis % t.ndim
  if reduction == "min_argmin":
    return jnp.min(t, axis=axis), jnp.argmin(t, axis=axis).astype(jnp.int32)
  idx = lax.broadcasted_iota(jnp.int32, t.shape, axis)

  def pick(a, b):
    (ta, ia), (tb, ib) = a, b
    take_a = (ta < tb) | ((ta == tb) & (ia < ib))
    return jnp.where(take_a, ta, tb), jnp.where(take_a, ia, ib)

  # (inf, n) is the identity: every real entry beats it on distance or, at inf, on index.
  init = (jnp.float32(jnp.inf), jnp.int32(t.shape[axis]))
  return lax.reduce((t, idx), init, pick, (axis,))


class Renderer:
  """Ray caster for one model, a fixed list of cameras and a fixed resolution.

  Attributes:
    camera_names: the rendered cameras, in output order.
    height, width: image size in pixels.
    tables: the static `SceneTables` (drawn geoms, cameras, light).
  """

  def __init__(
    self,
    mj_model: mujoco.MjModel,
    camera_names: Sequence[str],
    height: int,
    width: int,
    shadows: bool = True,
    *,
    geom_groups: Sequence[int] = (0, 1, 2),
    shadow_casters: str = "all",
    background: Sequence[float] = (0.52, 0.62, 0.72),
    ambient: Sequence[float] | None = None,
    headlight: Sequence[float] | None = None,
    light_diffuse: Sequence[float] | None = None,
    plane_checker: float = 0.0,
    checker_dark: float = 0.8,
    shadow_bias: float = 1e-3,
    depth_background: float = math.inf,
    depth_along_ray: bool = False,
    row_chunks: int = 1,
    cull_back_faces: bool = True,
    reduction: str = "variadic",
    geom_layout: str = "minor",
  ):
    """Builds the static tables.

    Args:
      mj_model: compiled model; its drawn geoms must be primitives.
      camera_names: cameras to render (names in the model).
      height: image rows.
      width: image columns.
      shadows: cast one shadow ray per pixel towards the light (about doubles the cost).
      geom_groups: geom groups drawn (the project draws 0..2; 3+ are collision-only).
      shadow_casters: "all" or "dynamic" (only geoms on bodies not welded to the world cast
        shadows; cheaper when the scenery has many geoms).
      background: RGB in [0, 1] of pixels that hit nothing.
      ambient: RGB ambient term; default = model light ambient + `vis.headlight.ambient`.
      headlight: RGB diffuse of a light at the camera; default `vis.headlight.diffuse` (if active).
      light_diffuse: RGB diffuse of the scene light; default that light's `diffuse` (or 0.7).
      plane_checker: checker cell size in metres on plane geoms (0 = flat colour).
      checker_dark: brightness factor of the dark checker cells.
      shadow_bias: metres a shadow ray starts off the surface towards the light (against acne).
      depth_background: depth value of background pixels.
      depth_along_ray: report distance along each pixel's ray instead of camera-z depth.
      row_chunks: render the image in this many sequential bands of rows (`lax.map`), to bound
        memory at large batch x resolution; must divide `height`.
      cull_back_faces: only front faces are seen, so a camera inside a geom sees through it, as
        MuJoCo's OpenGL renderer does by default (`mjRND_CULL_FACE`); False gives `mj_ray`'s
        semantics (a ray starting inside a solid sees its inside). Also applies to shadow rays.
      reduction: how the nearest geom is found: "variadic" (one fused (distance, index)
        reduction) or "min_argmin" (two reductions). Same image; a speed knob.
      geom_layout: position of the geom axis in the [pixels x geoms] intersection: "minor"
        (innermost; a row reduction for XLA) or "major" (outermost; a column reduction). Same
        image; a speed knob whose best value depends on the backend.

    Raises:
      ValueError: bad sizes or options, or what `build_scene_tables` rejects.
    """
    if int(height) <= 0 or int(width) <= 0:
      raise ValueError(f"height and width must be positive, got {height}x{width}")
    if int(row_chunks) <= 0 or int(height) % int(row_chunks):
      raise ValueError(f"row_chunks={row_chunks} must be positive and divide height={height}")
    colours = {"background": background, "ambient": ambient, "headlight": headlight,
               "light_diffuse": light_diffuse}
    for key, value in colours.items():
      if value is not None and np.size(value) != 3:
        raise ValueError(f"{key} must be an RGB triple, got {value!r}")
    self.camera_names = tuple(camera_names)
    self.height, self.width = int(height), int(width)
    self.shadows = bool(shadows)
    self.tables: SceneTables = build_scene_tables(
      mj_model, self.camera_names, tuple(geom_groups), shadow_casters
    )
    t = self.tables
    rgb3 = lambda v, d: np.asarray(d if v is None else v, np.float32).reshape(3)  # noqa: E731
    self._ambient = rgb3(ambient, t.ambient)
    self._headlight = rgb3(headlight, t.headlight)
    self._diffuse = rgb3(light_diffuse, t.light_diffuse)
    self._background = rgb3(background, None)
    self._plane_checker = float(plane_checker)
    self._checker_dark = float(checker_dark)
    self._shadow_bias = float(shadow_bias)
    self._depth_background = float(depth_background)
    self._depth_along_ray = bool(depth_along_ray)
    self._row_chunks = int(row_chunks)
    if reduction not in ("variadic", "min_argmin"):
      raise ValueError(f"reduction must be 'variadic' or 'min_argmin', got {reduction!r}")
    if geom_layout not in ("minor", "major"):
      raise ValueError(f"geom_layout must be 'minor' or 'major', got {geom_layout!r}")
    self.reduction = reduction
    self.geom_layout = geom_layout
    self.cull_back_faces = bool(cull_back_faces)
    # Camera-frame ray directions are (x_j, y_i, -1): one x per column, one y per row.
    tan = np.tan(np.deg2rad(t.cam_fovy) / 2.0)[:, None]  # [C, 1]
    cols = (2.0 * (np.arange(self.width) + 0.5) / self.width - 1.0)[None]
    rows = (1.0 - 2.0 * (np.arange(self.height) + 0.5) / self.height)[None]
    self._xs = (cols * tan * self.width / self.height).astype(np.float32)  # [C, W]
    self._ys = (rows * tan).astype(np.float32)  # [C, H]

  # ----------------------------------------------------------------------------------------------
  def render_data(self, data) -> dict[str, jax.Array]:
    """`render` on the poses of an `mjx.Data` (or a `mujoco.MjData`) after kinematics."""
    return self.render(data.geom_xpos, data.geom_xmat, data.cam_xpos, data.cam_xmat)

  def render(self, geom_xpos, geom_xmat, cam_xpos, cam_xmat) -> dict[str, jax.Array]:
    """Renders every camera of one world.

    Args:
      geom_xpos: [G, 3] world positions of all model geoms.
      geom_xmat: [G, 3, 3] (or [G, 9]) geom-to-world rotations.
      cam_xpos: [Ncam_all, 3] world positions of all model cameras.
      cam_xmat: [Ncam_all, 3, 3] (or [Ncam_all, 9]) camera-to-world rotations.

    Returns:
      dict with "rgb" [C, H, W, 3] uint8, "depth" [C, H, W] float32 (camera-z metres,
      `depth_background` where nothing is hit) and "segmentation" [C, H, W] int32 (geom id, -1
      background), C = len(camera_names).

    Raises:
      ValueError: an input of the wrong shape (named, with the expected shape).
    """
    t = self.tables
    gp = self._check("geom_xpos", geom_xpos, (t.ngeom, 3))
    gr = self._check("geom_xmat", geom_xmat, (t.ngeom, 3, 3))
    cp = self._check("cam_xpos", cam_xpos, (t.ncam, 3))
    cr = self._check("cam_xmat", cam_xmat, (t.ncam, 3, 3))
    frames = self._frames(gp[t.geom_ids], gr[t.geom_ids], cp[t.cam_ids], cr[t.cam_ids])
    ys = jnp.asarray(self._ys)
    k = self._row_chunks
    if k == 1:
      return self._render_rows(frames, ys)
    bands = ys.reshape(ys.shape[0], k, -1).transpose(1, 0, 2)  # [k, C, H/k]
    out = lax.map(lambda y: self._render_rows(frames, y), bands)
    # [k, C, H/k, W, ...] -> [C, H, W, ...]
    return {
      key: jnp.moveaxis(v, 0, 1).reshape((v.shape[1], self.height) + v.shape[3:])
      for key, v in out.items()
    }

  def _check(self, name: str, x, shape: tuple[int, ...]) -> jax.Array:
    x = jnp.asarray(x, jnp.float32)
    if x.shape == shape[:1] + (9,) and len(shape) == 3:
      x = x.reshape(shape)  # MjData stores rotations flattened.
    if x.shape != shape:
      raise ValueError(
        f"render: {name} has shape {x.shape}, expected {shape} for this model (per world; "
        "vmap the renderer over worlds)"
      )
    return x

  # ----------------------------------------------------------------------------------------------
  def _frames(self, gp, gr, cp, cr) -> dict:
    """Per-(camera, geom) quantities that are constant over pixels.

    With geom rotation R (geom to world, [V, 3, 3]) and camera rotation Q ([C, 3, 3]), a camera
    ray (o = camera position, direction Q u) is, in geom v's frame, origin R_v^T (o - p_v) and
    direction (R_v^T Q) u. M = R^T Q is folded here once so the pixel loop only does M u.
    """
    hi = lax.Precision.HIGHEST  # TF32 matmuls on GPU would put ~1e-3 errors into every pose.
    m = jnp.einsum("vki,ckj->cvij", gr, cr, precision=hi)  # [C, V, 3, 3]
    o = jnp.einsum("vki,cvk->cvi", gr, cp[:, None, :] - gp[None], precision=hi)  # [C, V, 3]
    light = jnp.einsum("vki,k->vi", gr, jnp.asarray(self.tables.light_dir), precision=hi)
    offset = jnp.einsum("vki,vk->vi", gr, gp, precision=hi)  # R^T p, for shadow rays.
    return {
      "m": [[m[..., i, j] for j in range(3)] for i in range(3)],  # m[i][j]: [C, V]
      "o": [o[..., i] for i in range(3)],  # [C, V]
      "light": [light[:, i] for i in range(3)],  # [V]
      "rot": [[gr[:, k, i] for i in range(3)] for k in range(3)],  # rot[k][i] = R[v, k, i]: [V]
      "offset": [offset[:, i] for i in range(3)],  # [V]
      "cam_pos": cp,  # [C, 3]
      "cam_rot": cr,  # [C, 3, 3]
    }

  def _render_rows(self, f: dict, ys: jax.Array) -> dict[str, jax.Array]:
    """Renders the rows whose camera-frame y values are `ys` [C, h] (all columns)."""
    tb = self.tables
    x = jnp.asarray(self._xs)[:, None, :]  # [C, 1, W]
    y = ys[:, :, None]  # [C, h, 1]
    t, v = self._primary(f, x, y)  # [C, h, W]
    hit = v >= 0
    vi = jnp.where(hit, v, 0)
    ts = jnp.where(hit, t, 0.0)

    def per_cam(p):  # [C, V] -> [C, h, W] at each pixel's geom
      return jnp.take_along_axis(p, vi.reshape(vi.shape[0], -1), axis=1).reshape(vi.shape)

    m = [[per_cam(f["m"][i][j]) for j in range(3)] for i in range(3)]
    d = [m[i][0] * x + m[i][1] * y - m[i][2] for i in range(3)]  # ray direction, geom frame
    q = [per_cam(f["o"][i]) + ts * d[i] for i in range(3)]
    gtype = jnp.asarray(tb.geom_type)[vi]
    size = [jnp.asarray(tb.geom_size[:, i])[vi] for i in range(3)]
    n = intersect.local_normal(gtype, tuple(q), tuple(size))
    light = [f["light"][i][vi] for i in range(3)]
    n_dot_d = intersect.dot(n, d)
    inv_n = lax.rsqrt(jnp.maximum(intersect.dot(n, n), 1e-30))
    # Face the normal towards the camera so back faces seen from inside shade like front faces.
    facing = jnp.where(n_dot_d > 0, -1.0, 1.0)
    cos_light = facing * intersect.dot(n, light) * inv_n
    cos_view = jnp.abs(n_dot_d) * inv_n * lax.rsqrt(intersect.dot(d, d))
    lit = jnp.float32(1.0)
    if self.shadows:
      lit = 1.0 - self._shadowed(f, x, y, ts).astype(jnp.float32)
    base = [jnp.asarray(tb.geom_rgb[:, c])[vi] for c in range(3)]
    if self._plane_checker > 0:
      cell = jnp.floor(q[0] / self._plane_checker) + jnp.floor(q[1] / self._plane_checker)
      dark = (gtype == intersect.PLANE) & (jnp.mod(cell, 2.0) == 1.0)
      base = [jnp.where(dark, b * self._checker_dark, b) for b in base]
    direct = jnp.maximum(cos_light, 0.0) * lit
    rgb = []
    for c in range(3):
      shade = self._ambient[c] + self._headlight[c] * cos_view + self._diffuse[c] * direct
      value = jnp.where(hit, jnp.clip(base[c] * shade, 0.0, 1.0), self._background[c])
      rgb.append(jnp.round(value * 255.0).astype(jnp.uint8))
    # t is in units of the camera-frame ray (x, y, -1), i.e. camera-z metres.
    depth = t * jnp.sqrt(x * x + y * y + 1.0) if self._depth_along_ray else t
    return {
      "rgb": jnp.stack(rgb, axis=-1),
      "depth": jnp.where(hit, depth, self._depth_background).astype(jnp.float32),
      "segmentation": jnp.where(hit, jnp.asarray(tb.geom_ids)[vi], -1).astype(jnp.int32),
    }

  def _primary(self, f: dict, x: jax.Array, y: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Nearest hit distance [C, h, W] (camera-z units) and visible-geom index (-1 = none)."""
    best_t = jnp.full(jnp.broadcast_shapes(x.shape, y.shape), jnp.inf, jnp.float32)
    best_v = jnp.full(best_t.shape, -1, jnp.int32)
    major = self.geom_layout == "major"
    axis = 0 if major else -1
    xg, yg = (x[None], y[None]) if major else (x[..., None], y[..., None])
    for group in self.tables.groups:

      def cam_geom(p, group=group):  # [C, V] -> [Gk, C, 1, 1] or [C, 1, 1, Gk]
        p = _take(p, group.index)
        return jnp.moveaxis(p, -1, 0)[:, :, None, None] if major else p[:, None, None, :]

      m = [[cam_geom(f["m"][i][j]) for j in range(3)] for i in range(3)]
      o = tuple(cam_geom(f["o"][i]) for i in range(3))
      d = tuple(m[i][0] * xg + m[i][1] * yg - m[i][2] for i in range(3))
      sizes = self._sizes(group, 3 if major else 0)
      t = intersect.INTERSECTORS[group.geom_type](o, d, sizes, front_only=self.cull_back_faces)
      tk, ik = _nearest(t, axis, self.reduction)
      closer = tk < best_t
      best_t = jnp.where(closer, tk, best_t)
      best_v = jnp.where(closer, group.index[0] + ik, best_v)
    return best_t, best_v

  def _shadowed(self, f: dict, x, y, ts) -> jax.Array:
    """Whether a ray from each pixel's hit point towards the light hits a caster: [C, h, W]."""
    rot_c = f["cam_rot"]
    light = self.tables.light_dir
    major = self.geom_layout == "major"
    axis = 0 if major else -1
    p = []
    for i in range(3):
      # World hit point = camera position + t * (camera ray direction Q u), nudged to the light.
      q = rot_c[:, i, :, None, None]  # row i of Q per camera: [C, 3, 1, 1]
      w = q[:, 0] * x + q[:, 1] * y - q[:, 2]
      pi = f["cam_pos"][:, i, None, None] + ts * w + self._shadow_bias * float(light[i])
      p.append(pi[None] if major else pi[..., None])  # [1, C, h, W] or [C, h, W, 1]
    blocked = jnp.zeros(ts.shape, bool)
    for group in self.tables.caster_groups:

      def geom(a, group=group):  # [V] -> [Gk, 1, 1, 1] or [Gk]
        a = _take(a, group.index)
        return a[:, None, None, None] if major else a

      rot = [[geom(f["rot"][k][i]) for i in range(3)] for k in range(3)]
      o = tuple(
        rot[0][i] * p[0] + rot[1][i] * p[1] + rot[2][i] * p[2] - geom(f["offset"][i])
        for i in range(3)
      )
      d = tuple(geom(f["light"][i]) for i in range(3))
      sizes = self._sizes(group, 3 if major else 0)
      t = intersect.INTERSECTORS[group.geom_type](o, d, sizes, front_only=self.cull_back_faces)
      # The variadic reduction stays fused with the intersection on CPU and GPU; XLA-CPU hands a
      # plain any/min reduction to a library call that needs its [pixels, geoms] input in memory.
      blocked = blocked | (_nearest(t, axis, "variadic")[0] < jnp.inf)
    return blocked

  def _sizes(self, group: GeomGroup, trailing: int) -> tuple[np.ndarray, ...]:
    """The group's MuJoCo sizes as three static [Gk] constants, with `trailing` unit axes."""
    s = self.tables.geom_size[group.index].reshape((-1, 3) + (1,) * trailing)
    return s[:, 0], s[:, 1], s[:, 2]
