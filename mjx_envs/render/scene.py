"""Static render tables read once from a compiled `mujoco.MjModel`.

Everything here is numpy and fixed at construction: which geoms are drawn (grouped by primitive
type so each type is one vectorised batch), their sizes and colours, which of them cast shadows,
the cameras' fovy, and the light. Only poses change per world and arrive at render time.
"""

import dataclasses

import mujoco
import numpy as np

from mjx_envs.render import intersect

# Used when the model has no active light: from above, slightly in front-left of the scene.
_DEFAULT_LIGHT_DIR = np.array([0.3, 0.3, 1.0]) / np.linalg.norm([0.3, 0.3, 1.0])
_DEFAULT_LIGHT_DIFFUSE = np.array([0.7, 0.7, 0.7])  # MuJoCo's default light diffuse.
# MuJoCo's default geom rgba; a geom with a material and this rgba takes the material's colour.
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)


@dataclasses.dataclass(frozen=True)
class GeomGroup:
  """A run of visible geoms of one primitive type, contiguous in `SceneTables` order."""

  geom_type: int  # mjtGeom code, one of intersect.PRIMITIVE_TYPES.
  index: np.ndarray  # [Gk] int32 positions in the visible-geom table (not MuJoCo geom ids).


@dataclasses.dataclass(frozen=True)
class SceneTables:
  """Static description of what a `Renderer` draws.

  Visible geoms are numbered 0..V-1 in type-grouped order; `geom_ids` maps them back to MuJoCo ids.
  """

  ngeom: int  # Number of geoms in the model (expected leading size of geom_xpos).
  ncam: int  # Number of cameras in the model (expected leading size of cam_xpos).
  geom_ids: np.ndarray  # [V] int32 MuJoCo geom ids of the drawn geoms.
  geom_type: np.ndarray  # [V] int32 mjtGeom codes.
  geom_size: np.ndarray  # [V, 3] float32 MuJoCo sizes.
  geom_rgb: np.ndarray  # [V, 3] float32 base colour in [0, 1].
  groups: tuple[GeomGroup, ...]  # Primary-ray batches, one per type present.
  caster_groups: tuple[GeomGroup, ...]  # Shadow-ray batches (the shadow-casting subset).
  cam_ids: np.ndarray  # [C] int32 MuJoCo camera ids, in the order requested.
  cam_fovy: np.ndarray  # [C] float32 vertical field of view in degrees.
  light_dir: np.ndarray  # [3] float32 unit vector from surfaces towards the light, world frame.
  light_diffuse: np.ndarray  # [3] float32 diffuse colour of the light.
  ambient: np.ndarray  # [3] float32 ambient term (scene light ambient + headlight ambient).
  headlight: np.ndarray  # [3] float32 diffuse colour of a light at the camera (0 = off).


def _name(model: mujoco.MjModel, obj: mujoco.mjtObj, i: int) -> str:
  return mujoco.mj_id2name(model, obj, i) or f"#{i}"


def _groups(types: np.ndarray, subset: np.ndarray) -> tuple[GeomGroup, ...]:
  out = []
  for code in intersect.PRIMITIVE_TYPES:
    idx = subset[types[subset] == code]
    if idx.size:
      out.append(GeomGroup(geom_type=code, index=idx.astype(np.int32)))
  return tuple(out)


def _light(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Direction towards the model's first active light, its diffuse and ambient colours."""
  active = np.flatnonzero(model.light_active) if model.nlight else np.zeros(0, int)
  if active.size == 0:
    return _DEFAULT_LIGHT_DIR, _DEFAULT_LIGHT_DIFFUSE, np.zeros(3)
  i = int(active[0])
  data = mujoco.MjData(model)
  # mj_forward places lights attached to bodies (and targeted lights) in the world frame.
  mujoco.mj_forward(model, data)
  if model.light_type[i] == mujoco.mjtLightType.mjLIGHT_POINT:
    # A point light has no direction: light the scene centre from the light's position.
    to_light = data.light_xpos[i] - model.stat.center
  else:
    # Directional and spot lights shine along light_xdir; image lights are treated the same.
    to_light = -data.light_xdir[i]
  norm = np.linalg.norm(to_light)
  direction = to_light / norm if norm > 0 else _DEFAULT_LIGHT_DIR
  return direction, np.asarray(model.light_diffuse[i]), np.asarray(model.light_ambient[i])


def build_scene_tables(
  model: mujoco.MjModel,
  camera_names: tuple[str, ...],
  geom_groups: tuple[int, ...] = (0, 1, 2),
  shadow_casters: str = "all",
) -> SceneTables:
  """Reads the static render tables from a compiled model.

  A geom is drawn when its group is in `geom_groups` and its alpha is > 0 (as `mj_ray`'s
  visibility rule).

  Args:
    model: the compiled MuJoCo model.
    camera_names: names of the cameras to render, in output order.
    geom_groups: geom groups to draw (the project convention: 0..2 visible, 3+ collision-only).
    shadow_casters: "all" (every drawn geom casts shadows) or "dynamic" (only geoms on bodies that
      can move, i.e. not welded to the world; static scenery still receives shadows).

  Returns:
    The `SceneTables`.

  Raises:
    ValueError: an unknown camera name, a camera that is not a fovy pinhole, a drawn geom that is
      not a primitive (mesh, hfield, sdf), an empty set of drawn geoms, or a bad option.
  """
  if shadow_casters not in ("all", "dynamic"):
    raise ValueError(f"shadow_casters must be 'all' or 'dynamic', got {shadow_casters!r}")
  if not camera_names:
    raise ValueError("camera_names is empty: give at least one camera to render")
  cam_ids = []
  for name in camera_names:
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cid < 0:
      known = [_name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
      raise ValueError(f"camera {name!r} not in the model; its cameras are {known}")
    if model.cam_projection[cid] != mujoco.mjtProjection.mjPROJ_PERSPECTIVE:
      raise ValueError(f"camera {name!r}: only perspective cameras are supported")
    if np.any(model.cam_sensorsize[cid] > 0):
      raise ValueError(
        f"camera {name!r} uses sensorsize/focal intrinsics; only fovy pinhole cameras are supported"
      )
    cam_ids.append(cid)

  groups_ok = np.isin(model.geom_group, np.asarray(geom_groups))
  rgba = np.array(model.geom_rgba, np.float32)
  # A material's colour applies where the geom keeps MuJoCo's default rgba (MuJoCo's own rule).
  for g in np.flatnonzero(model.geom_matid >= 0):
    if np.allclose(rgba[g], _DEFAULT_RGBA):
      rgba[g] = model.mat_rgba[model.geom_matid[g]]
  visible = np.flatnonzero(groups_ok & (rgba[:, 3] > 0))
  for g in visible:
    if model.geom_type[g] not in intersect.PRIMITIVE_TYPES:
      kind = mujoco.mjtGeom(model.geom_type[g]).name
      raise ValueError(
        f"geom {_name(model, mujoco.mjtObj.mjOBJ_GEOM, g)!r} (id {g}) is a {kind}, which the ray "
        "caster cannot draw; use primitives, or put it in a geom group >= 3 / give it alpha 0"
      )
  if visible.size == 0:
    raise ValueError(f"the model has no visible geoms in groups {tuple(geom_groups)}")

  # Type-grouped order makes every primary-ray batch a contiguous slice of the tables.
  order = np.concatenate(
    [visible[model.geom_type[visible] == code] for code in intersect.PRIMITIVE_TYPES]
  )
  types = np.asarray(model.geom_type[order], np.int32)
  local = np.arange(order.size)
  if shadow_casters == "dynamic":
    static = model.body_weldid[model.geom_bodyid[order]] == 0
    casters = local[~static]
  else:
    casters = local

  light_dir, light_diffuse, light_ambient = _light(model)
  head = model.vis.headlight
  headlight_on = bool(head.active)
  ambient = light_ambient + (np.asarray(head.ambient) if headlight_on else 0.0)
  headlight = np.asarray(head.diffuse) if headlight_on else np.zeros(3)
  f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
  return SceneTables(
    ngeom=int(model.ngeom),
    ncam=int(model.ncam),
    geom_ids=order.astype(np.int32),
    geom_type=types,
    geom_size=f32(model.geom_size[order]),
    geom_rgb=f32(rgba[order, :3]),
    groups=_groups(types, local),
    caster_groups=_groups(types, casters),
    cam_ids=np.asarray(cam_ids, np.int32),
    cam_fovy=f32(model.cam_fovy[cam_ids]),
    light_dir=f32(light_dir),
    light_diffuse=f32(light_diffuse),
    ambient=f32(ambient),
    headlight=f32(headlight),
  )
