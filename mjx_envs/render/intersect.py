"""Analytic ray intersections with MuJoCo's primitive geoms, in the geom's local frame.

Every `ray_*` function takes a ray origin `o` and direction `d` as 3-tuples of broadcastable arrays
(the x, y, z components, expressed in the geom's frame), the geom's MuJoCo `size` components, and
returns the ray parameter `t` of the nearest surface point with `t > t_min`, or `inf` for a miss;
the hit point is `o + t * d`. `d` need not be unit length: `t` is in units of `|d|` (the renderer
uses this to get camera-z depth for free). Components are kept as separate arrays, not stacked
`[..., 3]` arrays, so every operation is elementwise and XLA can fuse a whole
[pixels x geoms] intersection into the reduction that consumes it.

Semantics follow `mujoco.mj_ray` (checked against it in the tests):
- a ray starting inside a solid returns the exit point (the smallest positive root), unless
  `front_only=True`: then only front faces (outward normal against the ray) count, so a ray from
  inside a solid misses it -- what MuJoCo's renderer shows with back-face culling (its default
  `mjRND_CULL_FACE`), e.g. for a camera that sits inside a gripper geom. From outside a primitive
  the nearest hit is always a front face, so the two modes differ only for origins inside;
- planes are one-sided: only rays travelling downwards (`d_z < 0`) from above the plane hit it, and
  a plane with `size[0] > 0` / `size[1] > 0` is limited to `|x| <= size[0]` / `|y| <= size[1]`
  (size 0 = infinite);
- MuJoCo sizes: sphere (radius), capsule (radius, half-length of the segment along z), ellipsoid
  (three radii), cylinder (radius, half-height along z), box (three half-extents).

`local_normal` returns the (unnormalised) outward surface normal at a hit point for any type.
"""

from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco

Vec3 = tuple[jax.Array, jax.Array, jax.Array]

# Squared / plain magnitudes below which a direction component counts as zero. Rays from the
# renderer have |d| >= 1, so 1e-12 is far below anything that can occur except exact parallelism.
_TINY = 1e-12

PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
PRIMITIVE_TYPES = (PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX)
TYPE_NAMES = {
  PLANE: "plane",
  SPHERE: "sphere",
  CAPSULE: "capsule",
  ELLIPSOID: "ellipsoid",
  CYLINDER: "cylinder",
  BOX: "box",
}


def dot(a: Vec3, b: Vec3) -> jax.Array:
  """Componentwise dot product of two 3-tuples of arrays."""
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _nearest(t_min, *candidates: tuple[jax.Array, jax.Array]) -> jax.Array:
  """Smallest candidate root `t > t_min` among `(t, valid)` pairs, `inf` if none."""
  best = None
  for t, valid in candidates:
    t = jnp.where(valid & (t > t_min), t, jnp.inf)
    best = t if best is None else jnp.minimum(best, t)
  return best


def _roots(a, b, c):
  """Real roots `t0 <= t1` of `a t^2 + 2 b t + c = 0` for `a > 0`, and whether they exist."""
  disc = b * b - a * c
  sq = jnp.sqrt(jnp.maximum(disc, 0.0))
  inv_a = 1.0 / a
  return (-b - sq) * inv_a, (-b + sq) * inv_a, disc >= 0.0


def _safe(x):
  """`x` with exact or near zeros replaced by a tiny positive number, to divide by it."""
  return jnp.where(jnp.abs(x) < _TINY, _TINY, x)


def ray_plane(o: Vec3, d: Vec3, size, t_min=0.0, front_only=False) -> jax.Array:
  """One-sided plane z = 0 with normal +z; `size[0]`, `size[1]` half-extents (0 = infinite).

  Args:
    o: ray origin (x, y, z) in the plane's frame, arrays of any broadcastable shape.
    d: ray direction, same convention.
    size: MuJoCo geom size (at least 2 components; scalars or arrays broadcastable with `o`).
    t_min: only hits with `t > t_min` count.
    front_only: count only front-facing hits (planes are one-sided either way).

  Returns:
    `t` of the hit, `inf` for a miss; the broadcast shape of the inputs, float32.
  """
  t = -o[2] / _safe(d[2])
  x = o[0] + t * d[0]
  y = o[1] + t * d[1]
  inside = ((size[0] <= 0) | (jnp.abs(x) <= size[0])) & ((size[1] <= 0) | (jnp.abs(y) <= size[1]))
  del front_only  # the plane's only face is its front face
  return _nearest(t_min, (t, (d[2] < -_TINY) & inside))


def ray_sphere(o: Vec3, d: Vec3, size, t_min=0.0, front_only=False) -> jax.Array:
  """Sphere of radius `size[0]` at the origin. Args and returns as `ray_plane`."""
  t0, t1, real = _roots(dot(d, d), dot(o, d), dot(o, o) - size[0] * size[0])
  # The smaller root enters the solid (front face), the larger one leaves it.
  return _nearest(t_min, (t0, real), *(() if front_only else ((t1, real),)))


def ray_ellipsoid(o: Vec3, d: Vec3, size, t_min=0.0, front_only=False) -> jax.Array:
  """Axis-aligned ellipsoid with radii `size[0:3]`. Args and returns as `ray_plane`."""
  # Scaling space by 1/r maps the ellipsoid to the unit sphere and keeps the ray parameter t.
  inv = (1.0 / size[0], 1.0 / size[1], 1.0 / size[2])
  os = (o[0] * inv[0], o[1] * inv[1], o[2] * inv[2])
  ds = (d[0] * inv[0], d[1] * inv[1], d[2] * inv[2])
  t0, t1, real = _roots(dot(ds, ds), dot(os, ds), dot(os, os) - 1.0)
  return _nearest(t_min, (t0, real), *(() if front_only else ((t1, real),)))


def _side_roots(o: Vec3, d: Vec3, radius, half):
  """Roots on the infinite cylinder x^2 + y^2 = r^2 that lie within |z| <= half."""
  a = d[0] * d[0] + d[1] * d[1]
  b = o[0] * d[0] + o[1] * d[1]
  c = o[0] * o[0] + o[1] * o[1] - radius * radius
  # A ray parallel to the axis never crosses the side wall (the caps catch it).
  t0, t1, real = _roots(jnp.maximum(a, _TINY), b, c)
  real = real & (a > _TINY)
  ok0 = real & (jnp.abs(o[2] + t0 * d[2]) <= half)
  ok1 = real & (jnp.abs(o[2] + t1 * d[2]) <= half)
  return (t0, ok0), (t1, ok1), (a, b, c)


def ray_capsule(o: Vec3, d: Vec3, size, t_min=0.0, front_only=False) -> jax.Array:
  """Capsule: radius `size[0]`, segment half-length `size[1]` along z. As `ray_plane`."""
  radius, half = size[0], size[1]
  side0, side1, (a, b, c) = _side_roots(o, d, radius, half)
  a_full = dot(d, d)
  if front_only:
    # The capsule lies inside its infinite cylinder, whose cross-section at z = +-half is the end
    # sphere's equator: a ray entering the cylinder beyond an end can only enter the capsule
    # through that end's sphere. So one sphere test suffices, chosen by where the ray enters the
    # cylinder (or, parallel to the axis, by its direction).
    z0 = o[2] + side0[0] * d[2]
    sign = jnp.where(a > _TINY, jnp.where(z0 >= 0, 1.0, -1.0), jnp.where(d[2] < 0, 1.0, -1.0))
    oz = o[2] - sign * half
    u0, _, real = _roots(a_full, b + oz * d[2], c + oz * oz)
    return _nearest(t_min, side0, (u0, real & (sign * (o[2] + u0 * d[2]) >= half)))
  cands = [side0, side1]
  for sign in (1.0, -1.0):
    # End sphere centred at (0, 0, sign * half); only its part beyond the segment end is surface.
    oz = o[2] - sign * half
    u0, u1, real = _roots(a_full, b + oz * d[2], c + oz * oz)
    for u in (u0, u1):
      cands.append((u, real & (sign * (o[2] + u * d[2]) >= half)))
  return _nearest(t_min, *cands)


def ray_cylinder(o: Vec3, d: Vec3, size, t_min=0.0, front_only=False) -> jax.Array:
  """Cylinder: radius `size[0]`, half-height `size[1]` along z, flat caps. As `ray_plane`."""
  radius, half = size[0], size[1]
  side0, side1, _ = _side_roots(o, d, radius, half)
  inv_dz = 1.0 / _safe(d[2])
  moving = jnp.abs(d[2]) >= _TINY
  # Front faces: the entering side root and the one cap that faces the ray (the top cap, normal
  # +z, when travelling down). Otherwise both side roots and both caps.
  signs = (jnp.where(d[2] < 0, 1.0, -1.0),) if front_only else (1.0, -1.0)
  cands = [side0] if front_only else [side0, side1]
  for sign in signs:
    t = (sign * half - o[2]) * inv_dz
    x = o[0] + t * d[0]
    y = o[1] + t * d[1]
    cands.append((t, moving & (x * x + y * y <= radius * radius)))
  return _nearest(t_min, *cands)


def ray_box(o: Vec3, d: Vec3, size, t_min=0.0, front_only=False) -> jax.Array:
  """Axis-aligned box with half-extents `size[0:3]` (slab method). As `ray_plane`."""
  near = far = None
  for i in range(3):
    inv = 1.0 / _safe(d[i])
    ta = (-size[i] - o[i]) * inv
    tb = (size[i] - o[i]) * inv
    lo, hi = jnp.minimum(ta, tb), jnp.maximum(ta, tb)
    near = lo if near is None else jnp.maximum(near, lo)
    far = hi if far is None else jnp.minimum(far, hi)
  hit = near <= far
  # From inside the box `near` is negative and the exit `far` is the answer (as mj_ray).
  return _nearest(t_min, (near, hit), *(() if front_only else ((far, hit),)))


INTERSECTORS: dict[int, Callable[..., jax.Array]] = {
  PLANE: ray_plane,
  SPHERE: ray_sphere,
  CAPSULE: ray_capsule,
  ELLIPSOID: ray_ellipsoid,
  CYLINDER: ray_cylinder,
  BOX: ray_box,
}


def local_normal(geom_type: jax.Array, q: Vec3, size: Vec3) -> Vec3:
  """Outward, unnormalised surface normal at a point `q` on a geom, in the geom's frame.

  Evaluates every primitive's formula and selects by type, so it vectorises over mixed types.

  Args:
    geom_type: int array of MuJoCo `mjtGeom` codes (one of `PRIMITIVE_TYPES`), any shape.
    q: hit point (x, y, z) in the geom's frame, arrays broadcastable with `geom_type`.
    size: the geom's MuJoCo size components, broadcastable likewise.

  Returns:
    Normal components (nx, ny, nz), float32, not normalised (callers divide by the norm).
  """
  x, y, z = q
  # Unused size slots are 0 for some types; keep the (discarded) divisions below finite.
  size = tuple(jnp.where(s > 0, s, 1.0) for s in size)
  zero = jnp.zeros_like(x)
  one = jnp.ones_like(x)
  # Capsule: away from the closest point of the axis segment.
  cap_z = z - jnp.clip(z, -size[1], size[1])
  # Cylinder: side wall or cap, whichever surface the point is closer to.
  rho = jnp.sqrt(x * x + y * y)
  on_cap = jnp.abs(jnp.abs(z) - size[1]) < jnp.abs(rho - size[0])
  # Box: the face whose normalised coordinate is largest.
  rx, ry, rz = jnp.abs(x) / size[0], jnp.abs(y) / size[1], jnp.abs(z) / size[2]
  bx = (rx >= ry) & (rx >= rz)
  by = ~bx & (ry >= rz)
  bz = ~bx & ~by
  # Ellipsoid: gradient of x^2/a^2 + y^2/b^2 + z^2/c^2.
  per_type = {
    PLANE: (zero, zero, one),
    SPHERE: (x, y, z),
    CAPSULE: (x, y, cap_z),
    ELLIPSOID: (x / (size[0] * size[0]), y / (size[1] * size[1]), z / (size[2] * size[2])),
    CYLINDER: (
      jnp.where(on_cap, zero, x),
      jnp.where(on_cap, zero, y),
      jnp.where(on_cap, jnp.sign(z), zero),
    ),
    BOX: (
      jnp.where(bx, jnp.sign(x), zero),
      jnp.where(by, jnp.sign(y), zero),
      jnp.where(bz, jnp.sign(z), zero),
    ),
  }
  out = [zero, zero, zero]
  for code, normal in per_type.items():
    sel = geom_type == code
    out = [jnp.where(sel, n, o) for n, o in zip(normal, out)]
  return tuple(out)
