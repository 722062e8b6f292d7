"""Throughput of `mjx_envs.render.Renderer` on a LIBERO-like tabletop scene.

Prints one table row per (batch, resolution, shadows) for `jit(vmap(render))` of the env's two
cameras (agentview + wrist) per world, on whatever device JAX picks (printed first): worlds/s
(= control steps/s if every step renders both cameras; the H100 target is >= 10,000 at 128^2),
images/s, primary rays/s (shadow rays not counted), compiled temp memory and compile time. A
second section compares the renderer's speed knobs at one batch size.

  python benchmarks/bench_render.py                      # GPU: B 1..4096, 128 and 256, +-shadows
  python benchmarks/bench_render.py --batches=1,8,32     # CPU-sized run
  python benchmarks/bench_render.py --res=128 --batches=1024,4096 --nocompare   # quick GPU check

The scene (built here with MjSpec, ~50 drawn geoms + hidden collision geoms) is a floor, walls, a
table on four legs, a Panda-like arm of capsules with a box hand and fingers and the wrist camera,
and 10 objects (bowls and a basket as compounds, plates, cans, boxes, a ball, an ellipsoid).
Every world gets its own random arm pose, so no two images in a batch are the same.
"""

import math
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
# MJX-style programs are pathologically slow on XLA-CPU's fusion emitters (shared/specs/mjx.md
# section 2); the flag must be set before JAX picks a backend, and only where JAX still knows it
# (jax 0.11 on the GPU machine aborts on it).
from mjx_envs import evaluation  # noqa: E402

evaluation.configure_cpu_xla_flags()

from absl import app
from absl import flags
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_envs.render import Renderer  # noqa: E402

_BATCHES = flags.DEFINE_list("batches", None, "Batch sizes (worlds); default by device.")
_RES = flags.DEFINE_list("res", ["128", "256"], "Square resolutions.")
_SHADOWS = flags.DEFINE_list("shadows", ["on", "off"], "Shadow settings to time: on, off.")
_SECONDS = flags.DEFINE_float("seconds", 1.0, "Minimum timed seconds per row.")
_REDUCTION = flags.DEFINE_enum(
  "reduction", "variadic", ["variadic", "min_argmin"], "Renderer nearest-geom reduction."
)
_LAYOUT = flags.DEFINE_enum("layout", "minor", ["minor", "major"], "Renderer geom_layout.")
_COMPARE = flags.DEFINE_boolean(
  "compare", True, "Also time the reduction/layout/shadow-caster knobs at one batch size."
)
_MAX_PIXELS = flags.DEFINE_integer(
  "max_band_pixels", 1 << 27, "Pixels per row band across the batch before row_chunks > 1."
)

GPU_BATCHES = ("1", "64", "256", "1024", "4096")
CPU_BATCHES = ("1", "8", "32")  # XLA-CPU: keep batches <= 128 (shared/specs/mjx.md section 2).
_G = mujoco.mjtGeom
_ARM_BASE = np.array([-0.66, 0.0, 0.912])  # LIBERO MountedPanda base on the tabletop arena.


def _geom(body, kind, size, rgba, group=0, **kw):
  size = list(size) + [0] * (3 - len(size))
  return body.add_geom(type=kind, size=size, rgba=rgba, group=group, **kw)


def build_scene() -> mujoco.MjModel:
  """A tabletop scene of ~50 visible primitive geoms with "agentview" and wrist cameras."""
  spec = mujoco.MjSpec()
  spec.compiler.degree = False  # euler angles below are in radians
  world = spec.worldbody
  world.add_light(pos=[0, 0, 3], dir=[0.3, 0.2, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
  _geom(world, _G.mjGEOM_PLANE, (0, 0, 0.1), [0.35, 0.3, 0.25, 1])
  for y in (-1.5, 1.5):  # side walls
    _geom(world, _G.mjGEOM_BOX, (2.0, 0.02, 1.2), [0.85, 0.85, 0.8, 1], pos=[0, y, 1.2])
  _geom(world, _G.mjGEOM_BOX, (0.02, 1.5, 1.2), [0.85, 0.85, 0.8, 1], pos=[-1.6, 0, 1.2])
  # Table 1.0 x 1.2 x 0.05 with its top at z = 0.9 (LIBERO tabletop), four legs.
  _geom(world, _G.mjGEOM_BOX, (0.5, 0.6, 0.025), [0.55, 0.4, 0.25, 1], pos=[0, 0, 0.875])
  for sx in (-1, 1):
    for sy in (-1, 1):
      _geom(world, _G.mjGEOM_CYLINDER, (0.025, 0.425), [0.3, 0.3, 0.3, 1],
            pos=[0.45 * sx, 0.55 * sy, 0.425])
  # Arm mount (pedestal) and a Panda-like chain: hinge axes and link offsets after the Panda DH.
  pedestal = list(_ARM_BASE - [0, 0, 0.45])
  _geom(world, _G.mjGEOM_CYLINDER, (0.09, 0.45), [0.2, 0.2, 0.2, 1], pos=pedestal)
  white, dark = [0.95, 0.95, 0.95, 1], [0.15, 0.15, 0.15, 1]
  links = [  # (body offset from parent, joint axis, capsule fromto in the body, colour)
    ((0, 0, 0.0), (0, 0, 1), (0, 0, 0.0, 0, 0, 0.30), white),
    ((0, 0, 0.333), (0, 1, 0), (0, -0.06, 0, 0, 0.06, 0), white),
    ((0, 0, 0.0), (0, 0, 1), (0, 0, 0.0, 0, 0, 0.28), white),
    ((0.0825, 0, 0.316), (0, -1, 0), (0, -0.06, 0, 0, 0.06, 0), white),
    ((-0.0825, 0, 0.0), (0, 0, 1), (0, 0, 0.05, 0, 0, 0.33), white),
    ((0, 0, 0.384), (0, -1, 0), (0, -0.05, 0, 0, 0.05, 0), white),
    ((0.088, 0, 0.0), (0, 0, -1), (0, 0, 0, 0, 0, -0.06), dark),
  ]
  body = world.add_body(name="link0", pos=list(_ARM_BASE))
  _geom(body, _G.mjGEOM_CYLINDER, (0.08, 0.06), white, pos=[0, 0, 0.06])
  for i, (offset, axis, fromto, rgba) in enumerate(links):
    body = body.add_body(name=f"link{i + 1}", pos=list(offset))
    body.add_joint(name=f"joint{i + 1}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=list(axis))
    _geom(body, _G.mjGEOM_CAPSULE, (0.06,), rgba, fromto=list(fromto))
    _geom(body, _G.mjGEOM_SPHERE, (0.065,), rgba)  # joint housing
    _geom(body, _G.mjGEOM_CAPSULE, (0.07,), rgba, group=3, fromto=list(fromto))  # hidden collider
  hand = body.add_body(name="right_hand", pos=[0, 0, -0.107], quat=[0, 1, 0, 0])
  hand.add_camera(name="robot0_eye_in_hand", pos=[0.05, 0, 0], quat=[0, 0.7071068, 0.7071068, 0],
                  fovy=75)
  _geom(hand, _G.mjGEOM_BOX, (0.03, 0.1, 0.03), white, pos=[0, 0, 0.06])
  for s in (-1, 1):
    finger = hand.add_body(pos=[0, 0.03 * s, 0.1])
    finger.add_joint(type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, s, 0], range=[0, 0.04])
    _geom(finger, _G.mjGEOM_BOX, (0.01, 0.01, 0.025), white, pos=[0, 0, 0.025])
    _geom(finger, _G.mjGEOM_BOX, (0.008, 0.003, 0.01), dark, pos=[0, -0.008 * s, 0.04])
  # Objects on the table top (z = 0.9).
  def obj(pos):
    b = world.add_body(pos=[pos[0], pos[1], 0.9 + pos[2]])
    b.add_freejoint()
    return b
  for x, y, rgba in ((0.05, 0.2, [0.1, 0.1, 0.1, 1]), (0.15, -0.15, [0.9, 0.9, 0.9, 1])):
    bowl = obj((x, y, 0.0))  # bowl: base disc + 6 boxes as a rim
    _geom(bowl, _G.mjGEOM_CYLINDER, (0.04, 0.006), rgba, pos=[0, 0, 0.006])
    for k in range(6):
      a = 2 * math.pi * k / 6
      rim = [0.06 * math.cos(a), 0.06 * math.sin(a), 0.025]
      _geom(bowl, _G.mjGEOM_BOX, (0.008, 0.034, 0.02), rgba, pos=rim, euler=[0, 0, a])
  basket = obj((-0.15, 0.3, 0.0))
  _geom(basket, _G.mjGEOM_BOX, (0.08, 0.06, 0.005), [0.6, 0.45, 0.3, 1], pos=[0, 0, 0.005])
  for px, py, sx, sy in ((0.08, 0, 0.005, 0.06), (-0.08, 0, 0.005, 0.06), (0, 0.06, 0.08, 0.005),
                         (0, -0.06, 0.08, 0.005)):
    _geom(basket, _G.mjGEOM_BOX, (sx, sy, 0.04), [0.6, 0.45, 0.3, 1], pos=[px, py, 0.04])
  for x, y in ((0.25, 0.05), (-0.1, -0.25)):
    plate = obj((x, y, 0.0))
    _geom(plate, _G.mjGEOM_CYLINDER, (0.08, 0.005), [0.95, 0.95, 0.9, 1], pos=[0, 0, 0.005])
  for x, y, rgba in ((0.0, -0.05, [0.8, 0.1, 0.1, 1]), (0.3, 0.3, [0.1, 0.5, 0.8, 1])):
    can = obj((x, y, 0.0))
    _geom(can, _G.mjGEOM_CYLINDER, (0.033, 0.06), rgba, pos=[0, 0, 0.06])
  for x, y, rgba in ((-0.2, 0.0, [0.9, 0.7, 0.1, 1]), (0.3, -0.3, [0.2, 0.7, 0.2, 1])):
    box = obj((x, y, 0.0))
    _geom(box, _G.mjGEOM_BOX, (0.04, 0.06, 0.08), rgba, pos=[0, 0, 0.08], euler=[0, 0, 0.4])
  _geom(obj((0.1, 0.4, 0.04)), _G.mjGEOM_SPHERE, (0.04,), [0.9, 0.4, 0.1, 1])
  _geom(obj((-0.3, -0.1, 0.03)), _G.mjGEOM_ELLIPSOID, (0.05, 0.03, 0.03), [0.6, 0.2, 0.6, 1])
  # agentview: LIBERO tabletop pose and fovy.
  agentview = dict(pos=[0.6586, 0, 1.6104], quat=[0.638, 0.305, 0.305, 0.638], fovy=45)
  world.add_camera(name="agentview", **agentview)
  return spec.compile()


def random_poses(model: mujoco.MjModel, n: int, seed: int = 0) -> dict[str, np.ndarray]:
  """Geom and camera poses of `n` worlds with random arm joints, from C kinematics."""
  rng = np.random.default_rng(seed)
  data = mujoco.MjData(model)
  out = {k: [] for k in ("geom_xpos", "geom_xmat", "cam_xpos", "cam_xmat")}
  arm = [model.joint(f"joint{i + 1}").qposadr[0] for i in range(7)]
  home = np.array([0.0, -0.2, 0.0, -2.4, 0.0, 2.2, 0.8])
  for _ in range(n):
    data.qpos[:] = model.qpos0
    data.qpos[arm] = home + rng.uniform(-0.3, 0.3, 7)
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)  # mj_kinematics leaves cameras where they were.
    for k in out:
      out[k].append(np.array(getattr(data, k)).reshape(getattr(data, k).shape[0], -1))
  return {k: np.stack(v).reshape((n, -1, 3) if "pos" in k else (n, -1, 3, 3)).astype(np.float32)
          for k, v in out.items()}


ROW_FORMAT = (
  "{batch:>6} {res:>4} {shadows:>6} {knobs:>24} {bands:>5} {ms:>9.2f} {worlds_s:>10.0f} "
  "{img_s:>10.0f} {mrays:>9.1f} {temp:>9.1f} {compile:>9.1f}"
)
HEADER = (
  f"{'batch':>6} {'res':>4} {'shadow':>6} {'reduction/layout/casters':>24} {'bands':>5} "
  f"{'ms/call':>9} {'worlds/s':>10} {'images/s':>10} {'Mrays/s':>9} {'temp MiB':>9} "
  f"{'compile s':>9}"
)
CAMERAS = ("agentview", "robot0_eye_in_hand")


def time_row(
  model: mujoco.MjModel,
  poses: dict[str, np.ndarray],
  batch: int,
  res: int,
  shadows: bool,
  *,
  seconds: float = 2.0,
  max_band_pixels: int = 1 << 27,
  **knobs,
) -> dict:
  """Compiles and times `jit(vmap(render))` for one configuration.

  Args:
    model: the scene.
    poses: `random_poses` output; worlds cycle through it.
    batch: number of worlds per call (each renders both cameras).
    res: square image size.
    shadows: render with shadow rays.
    seconds: minimum timed wall time (at least 3 calls).
    max_band_pixels: above this many pixels per call, render in bands of rows (`row_chunks`).
    **knobs: further `Renderer` keyword arguments (reduction, geom_layout, shadow_casters).

  Returns:
    The table row as a dict (see `ROW_FORMAT`).
  """
  bands = 1
  while batch * len(CAMERAS) * res * res // bands > max_band_pixels and res % (bands * 2) == 0:
    bands *= 2
  renderer = Renderer(model, CAMERAS, res, res, shadows=shadows, row_chunks=bands, **knobs)
  idx = np.arange(batch) % poses["geom_xpos"].shape[0]
  args = [jnp.asarray(poses[k][idx]) for k in ("geom_xpos", "geom_xmat", "cam_xpos", "cam_xmat")]
  t0 = time.perf_counter()
  compiled = jax.jit(jax.vmap(renderer.render)).lower(*args).compile()
  compile_s = time.perf_counter() - t0
  mem = compiled.memory_analysis()
  temp_mib = mem.temp_size_in_bytes / 2**20 if mem is not None else float("nan")
  jax.block_until_ready(compiled(*args))  # warm-up
  calls, elapsed, t0 = 0, 0.0, time.perf_counter()
  while elapsed < seconds or calls < 3:
    jax.block_until_ready(compiled(*args))
    calls += 1
    elapsed = time.perf_counter() - t0
  images = calls * batch * len(CAMERAS)
  casters = knobs.get("shadow_casters", "all")
  return dict(
    batch=batch,
    res=res,
    shadows="on" if shadows else "off",
    knobs=f"{renderer.reduction}/{renderer.geom_layout}/{casters}",
    bands=bands,
    ms=1e3 * elapsed / calls,
    worlds_s=calls * batch / elapsed,
    img_s=images / elapsed,
    mrays=images * res * res / elapsed / 1e6,
    temp=temp_mib,
    compile=compile_s,
  )


def _row(model, poses, *args, **kwargs) -> None:
  """Prints one row; a failure (e.g. out of memory) is printed instead of ending the table."""
  try:
    print(ROW_FORMAT.format(**time_row(model, poses, *args, **kwargs)), flush=True)
  except Exception as e:  # noqa: BLE001 -- one bad configuration must not lose the others.
    print(f"{args} {kwargs}: failed: {type(e).__name__}: {str(e)[:200]}", flush=True)


def main(argv):
  del argv
  dev = jax.devices()[0]
  gpu = dev.platform == "gpu"
  batches = [int(b) for b in _BATCHES.value or (GPU_BATCHES if gpu else CPU_BATCHES)]
  model = build_scene()
  tables = Renderer(model, ("agentview",), 8, 8).tables
  kinds = ", ".join(
    f"{g.index.size} {mujoco.mjtGeom(g.geom_type).name[len('mjGEOM_'):].lower()}"
    for g in tables.groups
  )
  print(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}")
  print(f"scene: {model.ngeom} geoms, {tables.geom_ids.size} drawn ({kinds}); 2 cameras per world")
  poses = random_poses(model, 64)
  timing = dict(seconds=_SECONDS.value, max_band_pixels=_MAX_PIXELS.value)
  knobs = dict(reduction=_REDUCTION.value, geom_layout=_LAYOUT.value)
  print(HEADER)
  print("-" * len(HEADER))
  for res in (int(r) for r in _RES.value):
    for shadows in (s == "on" for s in _SHADOWS.value):
      for batch in batches:
        _row(model, poses, batch, res, shadows, **timing, **knobs)
  if _COMPARE.value:
    batch = max(b for b in batches if b <= 1024)
    print(f"knob comparison at batch {batch}, 128x128, shadows on:")
    for reduction in ("variadic", "min_argmin"):
      for layout in ("minor", "major"):
        _row(model, poses, batch, 128, True, reduction=reduction, geom_layout=layout, **timing)
    _row(model, poses, batch, 128, True, shadow_casters="dynamic", **timing, **knobs)


if __name__ == "__main__":
  app.run(main)
