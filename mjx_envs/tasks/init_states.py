"""Fixed initial states: deterministic sampling from BDDL regions, settling, validation, files.

Each task ships `init_files/<suite>/<task>.npy`, a float64 array `[N, state_size]` (N = 50). A
row is

  [ qpos (nq) | for each mocap fixture in BDDL order: pos (3), quat wxyz (4) ]

so the fixture poses are part of every initial state (libero.md section 6.3: LIBERO resamples them
at each reset and does not store them). qvel is zero. `python -m mjx_envs.tasks.make_init_states`
regenerates the files.

How a row is made (C MuJoCo, so it is fast and deterministic on one platform):
1. A `numpy.random.Generator` seeded from the suite and task name (`task_seed`).
2. Fixtures: position uniform in their init region's range, yaw uniform in `:yaw_rotation`.
   Articulations follow init predicates (`Open` -> drawer at -0.15, else closed). Region ranges
   are relative to the arena's workspace offset (`scene.world_ranges`; LIBERO's `reference_pos`).
3. Objects, supports first: `On x <table/floor region>` samples xy uniformly in the range;
   `On x <object>` centres x on it (+-5 mm); `On/In x <fixture site>` samples within the site box
   (kept inside by the object's radius; within 1 cm of the centre for `In`). The height comes from
   a ray cast down onto the collision geometry below, plus 2 mm of clearance. Then the yaw, for
   objects with an `ObjectModel.yaw_range` only (no draw otherwise, so suites without such objects
   reproduce their shipped files): uniform in it.
   LIBERO's facts (libero/envs/regions/workspace_region_sampler.py, objects/*.py): a movable
   object's sampled rotation is its class's `rotation` range about `rotation_axis`, never the
   region's `:yaw_rotation` (that is for fixtures); the table samplers build the quaternion in
   robosuite's xyzw order and `set_joint_qpos` stores it as MuJoCo's wxyz, so an angle t about
   "x" lands as a pure yaw of pi - t. Every LIBERO object class has a fixed rotation (lo == hi)
   except the books, (-pi/2, -pi/4) -> yaw in [-3pi/4, -pi/2]; `yaw_range` is that yaw moved into
   the stand-in's frame (`mjx_envs.objects.kitchenware`, `study`).
4. Arm joints: LIBERO's nominal `init_qpos` + N(0, 0.02^2) per joint; fingers at their init.
5. Rejection: any penetrating contact, or two footprints (boxes around each object's geoms)
   overlapping on the table or floor.
6. Settling: 0.6 s of physics with the robot held, then qvel := 0. The row is kept only if every
   init predicate holds, every object moved < 2 cm while settling and was at rest at the end.
   Settling runs the scene's physics with one change: the Newton solver may take up to
   `SETTLE_ITERATIONS` iterations instead of the env's 8 (`arena.py`). A light bowl (22 g, its
   4 base contacts 3 cm from its centre) landing on a box or a ramekin needs more than 8 to
   converge with elliptic cones and impratio 20; capped at 8, the unconverged contact force
   grew the penetration step by step until C MuJoCo ejected the stack (LIBERO-Spatial "on the
   ramekin": 19 of 30 laid-out samples flew apart, 0 with 100 iterations; pyramidal cones or
   impratio 1 also cured it but are not the env's physics). Newton stops at its tolerance, so
   scenes that converge within 8 iterations settle bit-identically either way (LIBERO-Goal,
   LIBERO-Object tasks 0, 3, 5). Rows settled this way also rest under the env's
   8-iteration physics (C MuJoCo, 0.5 s, robot held: < 1e-7 m on Spatial 3-5, Object 1-2).
   The shipped Spatial/Object files predate this; see `tests/mjx_envs/test_init_states.py` for
   why they are kept.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import os
import tempfile

import mujoco
import numpy as np

from mjx_envs.bddl import ProblemSpec
from mjx_envs.robot import panda
from mjx_envs.tasks import predicates
from mjx_envs.objects.base import yaw_quat
from mjx_envs.tasks.scene import Scene, world_ranges

N_STATES = 50
ARM_NOISE_STD = 0.02  # rad; the spread observed in LIBERO's saved init states
CLEARANCE = 0.002  # m dropped onto the support
SETTLE_STEPS = 300  # x 2 ms
MAX_SETTLE_SHIFT = 0.02  # m
REST_SPEED = 0.02  # m/s or rad/s, the largest object dof speed at the end of settling
OPEN_DRAWER_QPOS = -0.15
# Where an init `Open` / `Close` puts a joint, by kind (inside the predicate thresholds).
OPEN_QPOS = {"drawer": OPEN_DRAWER_QPOS, "door": -1.6}
CLOSED_QPOS = {"drawer": 0.005, "door": 0.0}
MAX_TRIES = 400
# Newton iteration caps while settling (see the module docstring); MuJoCo's defaults.
SETTLE_ITERATIONS = 100
SETTLE_LS_ITERATIONS = 50
INIT_DIR = os.path.join(os.path.dirname(__file__), "init_files")


class InitStateError(RuntimeError):
  """Sampling failed (no valid state found) or a state file is missing or malformed."""


def task_seed(suite: str, task: str) -> int:
  """A 63-bit seed from `suite/task` (sha256), stable across Python runs and platforms."""
  digest = hashlib.sha256(f"{suite}/{task}".encode()).digest()
  return int.from_bytes(digest[:8], "little") >> 1


@dataclasses.dataclass
class _Placement:
  name: str
  xy: np.ndarray
  support: str  # "arena", an object name, or a site name
  half: tuple[float, float]  # world-axis footprint half-extents at the sampled yaw


class Sampler:
  """Samples, settles and validates initial states of one task on its scene.

  Args:
    scene: the compiled scene (shared by tasks with the same structure).
    problem: this task's problem (its init predicates decide the placements).
  """

  def __init__(self, scene: Scene, problem: ProblemSpec):
    self.scene, self.problem = scene, problem
    # A private copy: the settling solver caps must not leak into the env's shared model.
    self.m = copy.deepcopy(scene.mj_model)
    self.m.opt.iterations = max(int(self.m.opt.iterations), SETTLE_ITERATIONS)
    self.m.opt.ls_iterations = max(int(self.m.opt.ls_iterations), SETTLE_LS_ITERATIONS)
    self.d = mujoco.MjData(self.m)
    self._init_check = predicates.GoalChecker(scene, problem.init, problem.source)
    self._arm_adr = [self._qadr(j) for j in panda.ARM_JOINTS]
    self._finger_adr = [self._qadr(j) for j in panda.FINGER_JOINTS]
    robot_joints = panda.ARM_JOINTS + panda.FINGER_JOINTS
    self._robot_dof = [int(self.m.jnt_dofadr[self._jid(j)]) for j in robot_joints]
    names = set(scene.entities)
    self._entity_geom = np.zeros(self.m.ngeom, bool)
    for e in scene.entities.values():
      self._entity_geom[list(e.geom_ids)] = True
    self._collision_geoms = np.flatnonzero(self._entity_geom)
    self._order = self._placement_order(names)

  def _jid(self, name):
    return mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_JOINT, name)

  def _qadr(self, name):
    return int(self.m.jnt_qposadr[self._jid(name)])

  def _placement_order(self, names):
    """Objects with their init predicate, supports before what stands on them."""
    rule = {}
    for p in self.problem.init:
      if p.name in ("On", "In") and p.args[0] in self.problem.object_names:
        if p.args[0] in rule:
          raise InitStateError(f"{self.problem.source}: {p.args[0]} has two placement predicates")
        rule[p.args[0]] = p
    missing = [o for o in self.problem.object_names if o not in rule]
    if missing:
      raise InitStateError(f"{self.problem.source}: no init '(On|In <object> <where>)' for "
                           f"{missing}")
    order, done = [], set()
    while len(order) < len(rule):
      progress = False
      for o, p in rule.items():
        if o in done:
          continue
        if p.args[1] in self.problem.object_names and p.args[1] not in done:
          continue
        order.append(p)
        done.add(o)
        progress = True
      if not progress:
        raise InitStateError(f"{self.problem.source}: cyclic init placements among "
                             f"{sorted(set(rule) - done)}")
    return order

  # ---- one sample ------------------------------------------------------------------------------

  def _place_fixtures(self, rng):
    m, d = self.m, self.d
    for name in self.scene.fixture_names:
      e = self.scene.entities[name]
      region = None
      for p in self.problem.init:
        if p.name == "On" and p.args[0] == name:
          region = self.problem.region(p.args[1])
      x0, y0, x1, y1 = world_ranges(region, self.scene.arena_kind)
      yaw = rng.uniform(*region.yaw_rotation[0]) if region.yaw_rotation else 0.0
      d.mocap_pos[e.mocap_id] = [rng.uniform(x0, x1), rng.uniform(y0, y1), self.scene.surface_z]
      d.mocap_quat[e.mocap_id] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
      for adr in e.joint_qpos_adr:
        d.qpos[adr] = 0.0
    for p in self.problem.init:
      if p.name in ("Open", "Close"):
        target = p.args[0]
        joints = (self.scene.sites[target].joint_names if target in self.scene.sites
                  else self.scene.entities[target].joint_names)
        table = OPEN_QPOS if p.name == "Open" else CLOSED_QPOS
        for j in joints[:1] if p.name == "Open" else joints:
          d.qpos[self._qadr(j)] = table[predicates.joint_kind(j)]
      elif p.name in ("Turnon", "Turnoff"):
        for j in self.scene.entities[p.args[0]].joint_names:
          d.qpos[self._qadr(j)] = 1.0 if p.name == "Turnon" else -0.003

  def _support_height(self, x, y) -> float:
    """Top of the highest scene collision geom under (x, y): a ray cast down from 3 m.

    Only collision geoms of the task's entities count (not render-only geoms, not the robot).
    """
    m, d = self.m, self.d
    pnt, vec = np.array([x, y, 3.0]), np.array([0.0, 0.0, -1.0])
    best = np.inf
    for g in self._collision_geoms:
      if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
        dist = (3.0 - d.geom_xpos[g][2]) if d.geom_xmat[g][8] > 0.99 else -1.0
      else:
        dist = mujoco.mju_rayGeom(d.geom_xpos[g], d.geom_xmat[g], m.geom_size[g], pnt, vec,
                                  int(m.geom_type[g]))
      if 0 <= dist < best:
        best = dist
    return 3.0 - best if np.isfinite(best) else self.scene.surface_z

  def _set_object(self, name, xyz, yaw=None):
    e = self.scene.entities[name]
    quat = (1.0, 0.0, 0.0, 0.0) if yaw is None else yaw_quat(yaw)
    self.d.qpos[e.qpos_adr:e.qpos_adr + 7] = [*xyz, *quat]

  def _sample_once(self, rng) -> bool:
    m, d = self.m, self.d
    mujoco.mj_resetData(m, d)
    # Park every object far away so rays and contacts only see what is placed.
    for i, name in enumerate(self.problem.object_names):
      self._set_object(name, (20.0 + i, 20.0, -5.0))
    d.qpos[self._arm_adr] = panda.INIT_ARM_QPOS + rng.normal(0.0, ARM_NOISE_STD, 7)
    d.qpos[self._finger_adr] = panda.INIT_FINGER_QPOS
    self._place_fixtures(rng)
    mujoco.mj_forward(m, d)
    placed: list[_Placement] = []
    for p in self._order:
      obj, where = p.args
      model = self.scene.object_models[obj]
      if where in self.problem.object_names:
        base = next(q for q in placed if q.name == where)
        xy = base.xy + rng.uniform(-0.005, 0.005, 2)
        support = where
      elif where in self.scene.sites and self.scene.sites[where].parent is not None:
        sid = self.scene.sites[where].site_id
        half = np.asarray(self.scene.sites[where].size)
        rot = d.site_xmat[sid].reshape(3, 3)
        if p.name == "In":
          world_half = np.abs(rot @ half)
          lim = np.clip(min(world_half[:2]) - 0.005, 0.0, 0.01)
          offset = np.array([*rng.uniform(-lim, lim, 2), 0.0])
        else:
          lim = np.clip(half[:2] - model.radius, 0.0, 0.03)
          offset = rot @ np.array([*rng.uniform(-lim, lim), 0.0])
        xy = d.site_xpos[sid][:2] + offset[:2]
        support = where
      else:
        x0, y0, x1, y1 = world_ranges(self.problem.region(where), self.scene.arena_kind)
        xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        support = "arena"
      yaw = None if model.yaw_range is None else float(rng.uniform(*model.yaw_range))
      z = self._support_height(*xy) - model.bottom_z + CLEARANCE
      self._set_object(obj, (xy[0], xy[1], z), yaw)
      mujoco.mj_forward(m, d)
      placed.append(_Placement(obj, xy, support, model.footprint(yaw or 0.0)))
    return self._valid_layout(placed)

  def _valid_layout(self, placed) -> bool:
    d = self.d
    for i in range(d.ncon):
      c = d.contact[i]
      if c.dist < -1e-3 and self._entity_geom[c.geom[0]] and self._entity_geom[c.geom[1]]:
        return False
    on_arena = [p for p in placed if p.support == "arena"]
    for i, a in enumerate(on_arena):
      for b in on_arena[i + 1:]:
        gap = np.abs(a.xy - b.xy) - (np.asarray(a.half) + np.asarray(b.half))
        if np.all(gap < 0):  # footprints overlap in x and in y
          return False
    return True

  def _settle(self) -> bool:
    m, d = self.m, self.d
    objs = [self.scene.entities[o] for o in self.problem.object_names]
    start = np.array([d.qpos[e.qpos_adr:e.qpos_adr + 3] for e in objs])
    robot_q = d.qpos[self._arm_adr + self._finger_adr].copy()
    d.qvel[:] = 0.0
    for _ in range(SETTLE_STEPS):
      mujoco.mj_step(m, d)
      # Hold the robot where it was sampled: it carries no controller here.
      d.qpos[self._arm_adr + self._finger_adr] = robot_q
      d.qvel[self._robot_dof] = 0.0
    end = np.array([d.qpos[e.qpos_adr:e.qpos_adr + 3] for e in objs])
    dof = [int(m.jnt_dofadr[self._jid(self.scene.object_models[o].free_joint_name)])
           for o in self.problem.object_names]
    speed = max(np.abs(d.qvel[a:a + 6]).max() for a in dof)
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    if np.linalg.norm(end - start, axis=1).max() > MAX_SETTLE_SHIFT or speed > REST_SPEED:
      return False
    return bool(self._init_check.check_view(predicates.PhysicsView.from_mujoco(d)))

  def row(self) -> np.ndarray:
    """The current state as an init-state row (see the module docstring)."""
    parts = [np.array(self.d.qpos, np.float64)]
    for name in self.scene.fixture_names:
      e = self.scene.entities[name]
      parts += [np.array(self.d.mocap_pos[e.mocap_id]), np.array(self.d.mocap_quat[e.mocap_id])]
    return np.concatenate(parts)

  def sample(self, rng: np.random.Generator) -> np.ndarray:
    """One valid, settled state row.

    Raises:
      InitStateError: no valid state in `MAX_TRIES` attempts (the message names the task).
    """
    for _ in range(MAX_TRIES):
      if self._sample_once(rng) and self._settle():
        return self.row()
    raise InitStateError(f"{self.problem.source}: no valid initial state in {MAX_TRIES} tries")


def generate(scene: Scene, problem: ProblemSpec, suite: str, task: str, n: int = N_STATES):
  """`[n, state_size]` float64 initial states of one task, deterministic in (suite, task)."""
  sampler = Sampler(scene, problem)
  rng = np.random.default_rng(task_seed(suite, task))
  return np.stack([sampler.sample(rng) for _ in range(n)])


def apply_row(scene: Scene, row: np.ndarray, d: mujoco.MjData) -> None:
  """Writes a row into C MuJoCo data (qpos, mocap poses; qvel := 0) and runs `mj_forward`."""
  m = scene.mj_model
  d.qpos[:] = row[:m.nq]
  d.qvel[:] = 0.0
  for i, name in enumerate(scene.fixture_names):
    e = scene.entities[name]
    o = m.nq + 7 * i
    d.mocap_pos[e.mocap_id] = row[o:o + 3]
    d.mocap_quat[e.mocap_id] = row[o + 3:o + 7]
  mujoco.mj_forward(m, d)


def path_for(suite: str, task: str, root: str = INIT_DIR) -> str:
  return os.path.join(root, suite, f"{task}.npy")


def save(path: str, states: np.ndarray) -> None:
  """Writes `states` to `path` atomically (temporary sibling + os.replace)."""
  os.makedirs(os.path.dirname(path), exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".npy.tmp")
  try:
    with os.fdopen(fd, "wb") as f:
      np.save(f, np.asarray(states, np.float64))
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise


def load(path: str, state_size: int) -> np.ndarray:
  """Reads and validates an init-state file.

  Raises:
    InitStateError: missing file, wrong dtype/shape, or non-finite values; the message names the
      file, the shape found and the shape expected.
  """
  if not os.path.exists(path):
    raise InitStateError(f"{path}: initial-state file missing; run "
                         "`python -m mjx_envs.tasks.make_init_states`")
  states = np.load(path, allow_pickle=False)
  if states.ndim != 2 or states.shape[1] != state_size or states.shape[0] < 1:
    raise InitStateError(f"{path}: shape {states.shape}, expected (N, {state_size}) "
                         "= (N, nq + 7 * n_fixtures)")
  if not np.all(np.isfinite(states)):
    raise InitStateError(f"{path}: contains non-finite values")
  return states
