"""Batched pure-JAX ray-cast rendering of MuJoCo primitive geoms.

`Renderer(mj_model, camera_names, height, width, shadows=True)` is built once per model; its
`render(geom_xpos, geom_xmat, cam_xpos, cam_xmat)` / `render_data(data)` is pure and runs under
`jit` and `vmap` over worlds on CPU and GPU. It returns `rgb` [n_cam, H, W, 3] uint8 (upright: row
0 is the top), `depth` [n_cam, H, W] float32 (camera-z distance in metres; `inf` on background by
default) and `segmentation` [n_cam, H, W] int32 (MuJoCo geom id, -1 on background). Geoms in groups
0..2 with alpha > 0 are drawn; sites are not.

Example:
  renderer = Renderer(mj_model, ("agentview", "robot0_eye_in_hand"), 128, 128)
  images = jax.jit(jax.vmap(renderer.render_data))(batched_mjx_data)["rgb"]  # [B, 2, 128, 128, 3]
"""

from mjx_envs.render.intersect import local_normal
from mjx_envs.render.intersect import ray_box
from mjx_envs.render.intersect import ray_capsule
from mjx_envs.render.intersect import ray_cylinder
from mjx_envs.render.intersect import ray_ellipsoid
from mjx_envs.render.intersect import ray_plane
from mjx_envs.render.intersect import ray_sphere
from mjx_envs.render.renderer import Renderer
from mjx_envs.render.scene import SceneTables
from mjx_envs.render.scene import build_scene_tables

__all__ = [
  "Renderer",
  "SceneTables",
  "build_scene_tables",
  "local_normal",
  "ray_box",
  "ray_capsule",
  "ray_cylinder",
  "ray_ellipsoid",
  "ray_plane",
  "ray_sphere",
]
