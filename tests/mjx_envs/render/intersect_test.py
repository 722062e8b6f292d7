"""Ray-primitive intersections against MuJoCo's C `mj_ray` and against closed-form cases."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_envs.render import intersect

# Sizes in MuJoCo's convention; the plane is bounded to test its extents.
SIZES = {
  intersect.PLANE: (0.3, 0.2, 0.1),
  intersect.SPHERE: (0.2, 0.0, 0.0),
  intersect.CAPSULE: (0.1, 0.2, 0.0),
  intersect.ELLIPSOID: (0.1, 0.2, 0.3),
  intersect.CYLINDER: (0.15, 0.1, 0.0),
  intersect.BOX: (0.1, 0.2, 0.3),
}
N_RAYS = 2000


def _single_geom(code, size, pos, quat):
  spec = mujoco.MjSpec()
  spec.worldbody.add_geom(
    type=mujoco.mjtGeom(code), size=list(size), pos=list(pos), quat=list(quat)
  )
  model = spec.compile()
  data = mujoco.MjData(model)
  mujoco.mj_forward(model, data)
  return model, data


def _local_t(code, size, o_local, d_local, front_only=False):
  """Our intersector on [N] rays given in the geom frame (float32)."""
  fn = jax.jit(
    lambda o, d: intersect.INTERSECTORS[code](tuple(o.T), tuple(d.T), size, front_only=front_only)
  )
  return np.asarray(fn(jnp.asarray(o_local, jnp.float32), jnp.asarray(d_local, jnp.float32)))


@pytest.mark.parametrize("code", list(SIZES), ids=lambda c: intersect.TYPE_NAMES[c])
def test_matches_mj_ray_on_random_rays(code):
  """Hit/miss, distance and normal agree with C `mj_ray` on a randomly posed geom.

  Half the rays start 1.5 m away aimed near the geom (many graze its silhouette), half start in
  the geom's neighbourhood with random directions (many start inside: mj_ray returns the exit).
  Tolerances: distances to 5e-5 m and unit normals to 1e-3 -- float32 against MuJoCo's float64;
  measured worst cases are ~1.3e-5 m and ~1.5e-4 (near-tangent rays), and 0 hit/miss flips.
  """
  rng = np.random.default_rng(code)
  quat = rng.normal(size=4)
  quat /= np.linalg.norm(quat)
  model, data = _single_geom(code, SIZES[code], rng.uniform(-0.2, 0.2, 3), quat)
  rot, pos = data.geom_xmat[0].reshape(3, 3), data.geom_xpos[0]
  half = N_RAYS // 2
  far = rng.normal(size=(half, 3))
  far = pos + 1.5 * far / np.linalg.norm(far, axis=1, keepdims=True)
  near = pos + rng.uniform(-0.35, 0.35, (N_RAYS - half, 3))
  origin = np.concatenate([far, near])
  aim = pos + rng.uniform(-0.35, 0.35, (half, 3))
  vec = np.concatenate([aim - far, rng.normal(size=near.shape)])
  vec /= np.linalg.norm(vec, axis=1, keepdims=True)

  ref_t = np.empty(N_RAYS)
  ref_n = np.empty((N_RAYS, 3))
  geomid, normal = np.zeros(1, np.int32), np.zeros(3)
  for k in range(N_RAYS):
    ref_t[k] = mujoco.mj_ray(model, data, origin[k], vec[k], None, 1, -1, geomid, normal)
    ref_n[k] = normal

  size = tuple(np.float32(s) for s in model.geom_size[0])
  o_local, d_local = (origin - pos) @ rot, vec @ rot
  t = _local_t(code, size, o_local, d_local)
  hit, ref_hit = np.isfinite(t), ref_t >= 0
  np.testing.assert_array_equal(hit, ref_hit)
  assert 0.1 * N_RAYS < hit.sum() < 0.9 * N_RAYS  # both outcomes well represented
  np.testing.assert_allclose(t[hit], ref_t[hit], atol=5e-5)
  # Exits (outward normal along the ray) are the rays that start inside the solid.
  exits = hit & ((ref_n * vec).sum(1) > 0)
  if code != intersect.PLANE:
    assert exits.sum() > 20
  # front_only keeps every entry hit and drops exactly the exits.
  t_front = _local_t(code, size, o_local, d_local, front_only=True)
  np.testing.assert_array_equal(np.isfinite(t_front), hit & ~exits)
  np.testing.assert_array_equal(t_front[hit & ~exits], t[hit & ~exits])

  q = o_local[hit] + t[hit, None] * d_local[hit]
  sizes = tuple(np.full(hit.sum(), s, np.float32) for s in size)
  n = np.stack(intersect.local_normal(np.full(hit.sum(), code), tuple(q.T), sizes), -1)
  n = np.asarray(n) @ rot.T
  n /= np.linalg.norm(n, axis=1, keepdims=True)
  np.testing.assert_allclose(n, ref_n[hit], atol=1e-3)


def _one(code, size, o, d, front_only):
  return float(_local_t(code, size, np.array([o]), np.array([d]), front_only)[0])


@pytest.mark.parametrize("front_only", [False, True])
@pytest.mark.parametrize(
  "code, size, origin, direction, expected, inside",
  [
    # Capsule along its axis: the ray meets an end sphere at |z| = half + radius; slightly off
    # the axis from below it meets the bottom sphere at z = -0.2 - sqrt(0.1^2 - 0.02^2).
    (intersect.CAPSULE, (0.1, 0.2, 0), (0, 0, 1), (0, 0, -1), 1 - 0.3, False),
    (intersect.CAPSULE, (0.1, 0.2, 0), (0.02, 0, -1), (0, 0, 1), 0.8 - np.sqrt(0.0096), False),
    # ...and from inside the segment it exits through the bottom cap sphere.
    (intersect.CAPSULE, (0.1, 0.2, 0), (0, 0, 0.1), (0, 0, -1), 0.1 + 0.3, True),
    # Oblique ray entering the infinite cylinder above the segment end (at z = 0.3) enters the
    # capsule through the top sphere: (t - 1)^2 + (1 - t)^2 = 0.1^2.
    (intersect.CAPSULE, (0.1, 0.2, 0), (-1, 0, 1.2), (1, 0, -1), 1 - np.sqrt(0.005), False),
    # Ray parallel to the axis but off it by less than the radius: flat cylinder cap, not side.
    (intersect.CYLINDER, (0.1, 0.2, 0), (0.05, 0.05, 1), (0, 0, -2), (1 - 0.2) / 2, False),
    (intersect.CYLINDER, (0.1, 0.2, 0), (0.05, 0.05, -1), (0, 0, 1), 1 - 0.2, False),
    # Ray parallel to the axis outside the radius misses the cylinder.
    (intersect.CYLINDER, (0.1, 0.2, 0), (0.08, 0.08, 1), (0, 0, -1), np.inf, False),
    # Horizontal ray at the height of the cap plane region hits the side wall.
    (intersect.CYLINDER, (0.1, 0.2, 0), (1, 0, 0.15), (-1, 0, 0), 0.9, False),
    # Box from inside along x exits at the face; ray pointing away from a box misses.
    (intersect.BOX, (0.1, 0.2, 0.3), (0.05, 0, 0), (1, 0, 0), 0.05, True),
    (intersect.BOX, (0.1, 0.2, 0.3), (0.5, 0, 0), (1, 0, 0), np.inf, False),
    # Sphere behind the origin: both roots negative -> miss (no "inside-out" false hit).
    (intersect.SPHERE, (0.2, 0, 0), (0, 0, 1), (0, 0, 1), np.inf, False),
    # Ellipsoid along its longest axis.
    (intersect.ELLIPSOID, (0.1, 0.2, 0.3), (0, 0, 1), (0, 0, -1), 0.7, False),
    # Plane from above hits, from below misses (one-sided), beyond its extent misses.
    (intersect.PLANE, (0.3, 0.2, 0.1), (0, 0, 1), (0, 0, -1), 1.0, False),
    (intersect.PLANE, (0.3, 0.2, 0.1), (0, 0, -1), (0, 0, 1), np.inf, False),
    (intersect.PLANE, (0.3, 0.2, 0.1), (0.35, 0, 1), (0, 0, -1), np.inf, False),
    (intersect.PLANE, (0.0, 0.0, 0.1), (50.0, 0, 1), (0, 0, -1), 1.0, False),  # size 0 = infinite
  ],
)
def test_closed_form_cases(code, size, origin, direction, expected, inside, front_only):
  """Caps, axis-parallel rays, inside origins, misses; exact to 1e-6 (float32 rounding).

  With front_only, rays from inside a solid miss it (back faces culled); others are unchanged.
  """
  t = _one(code, tuple(np.float32(s) for s in size), origin, direction, front_only)
  if np.isinf(expected) or (inside and front_only):
    assert np.isinf(t)
  else:
    assert t == pytest.approx(expected, abs=1e-6)


def test_t_min_skips_near_hits():
  """With t_min past the entry point the exit is returned; past both roots it is a miss."""
  size = (np.float32(0.2), np.float32(0), np.float32(0))
  o, d = (jnp.float32(0), jnp.float32(0), jnp.float32(1)), (0.0, 0.0, -1.0)
  assert float(intersect.ray_sphere(o, d, size, t_min=0.0)) == pytest.approx(0.8, abs=1e-6)
  assert float(intersect.ray_sphere(o, d, size, t_min=0.9)) == pytest.approx(1.2, abs=1e-6)
  assert np.isinf(float(intersect.ray_sphere(o, d, size, t_min=1.3)))
