"""Scene assembly: a parsed BDDL problem -> arena + Panda + fixtures + objects -> compiled MjModel.

  scene = build_scene(parse_bddl_file(path))
  scene.mj_model      # compiled; mjx.put_model accepts it
  scene.entities      # per fixture/object: body, geoms, qpos / mocap addresses

Layout rules (the `mjx_envs` contracts):
- `make_arena(kind)` (kind from the problem class) then `add_panda` at LIBERO's base pose, so qpos
  starts with the 7 arm and 2 finger joints;
- objects in BDDL `(:objects)` order, each with a free joint (7 qpos), then fixtures in
  `(:fixtures)` order. Fixtures are mocap bodies (their pose is part of each initial state, see
  `mjx_envs.tasks.init_states`) whose articulated parts (drawers, knob) add slide/hinge joints
  after all free joints, as in LIBERO's state vector;
- every region with `:ranges` on an arena fixture (`main_table`, `floor`) becomes a box site
  `<target>_<region>` like LIBERO's TargetZone: half-size (range_x/2, range_y/2, 0.007), 0.02 m
  above the table body origin (0.005 m below the support surface; the floor uses the same offset);
- ranges are relative to the arena's workspace offset (`arena.workspace_offset`, LIBERO's table
  offset: (-0.2, 0) for the study, zero elsewhere), so BDDL files keep LIBERO's numbers;
  `world_ranges` is the one place that adds it (zone sites, fixture poses, the init sampler);
- regions without ranges name a site of their target (`wooden_cabinet_1_top_side`), which must
  exist in that object's model.

Contact budget. MJX allocates contact slots for every candidate geom pair. Collision categories
(`mjx_envs.collision`) keep statics apart and the objects' contact layers (`mjx_envs.objects.base`)
keep rims and walls off supports; on top of that `_prune_pairs` excludes body pairs that no task
of the scene's structure brings together (e.g. two distractors, a distractor and the basket).
The custom numeric `max_contact_points` (`MAX_CONTACT_POINTS`) caps the contacts MJX keeps per
step. `Scene.contact_report()` gives the counts (measured with the capsule finger pads and the
handled cabinet: LIBERO-Spatial 83 candidate pairs, 200 slots before the cap; LIBERO-Object 53-76
pairs, 140-214 slots; LIBERO-Goal 92 pairs, 239 slots).

Missing stand-ins. `find_missing(problem)` (`mjx_envs.tasks.stand_ins`) lists everything a
problem names that cannot be built; `build_spec` raises all of it as one `MissingNamesError`
before building anything.
"""

from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np

from mjx_envs import arena, collision
from mjx_envs.bddl import ProblemSpec
from mjx_envs.objects import ARENA_FIXTURES, ObjectModel, make_object
from mjx_envs.robot import panda
# Re-exported: callers catch these from here.
from mjx_envs.tasks.stand_ins import (  # pylint: disable=unused-import
  PROBLEM_ARENAS,
  MissingNames,
  MissingNamesError,
  SceneError,
  find_missing,
  placement_region,
)

# Arena fixture type -> its body (None: the floor plane is on the world body).
ARENA_FIXTURE_BODY = {"table": arena.TABLE_BODY, "kitchen_table": arena.TABLE_BODY,
                      "living_room_table": arena.TABLE_BODY, "study_table": arena.TABLE_BODY,
                      "floor": None}
# TargetZone sites: half-height and offset below the support surface (LIBERO: 0.02 above the table
# body origin, whose top is 0.025 above it).
ZONE_HALF_Z = 0.007
ZONE_BELOW_SURFACE = 0.005
# MJX-JAX keeps at most this many contacts per step (the deepest; custom numeric
# `max_contact_points`), which bounds the constraint rows the solver sees. A resting scene uses
# ~20-30 (4 per box resting on a box or plane) and a grasp adds ~4-8.
MAX_CONTACT_POINTS = 64


@dataclasses.dataclass(frozen=True)
class EntityInfo:
  """Where one fixture or object lives in the compiled model.

  Attributes:
    name: BDDL instance name.
    type_name: BDDL type.
    kind: "object" (free joint), "fixture" (mocap body) or "arena" (table / floor).
    body_id: root body (-1 for the floor, which is a world geom).
    geom_ids: every collision-capable geom of the entity (root and parts), for contact checks.
    qpos_adr: first qpos index of the free joint (objects), else -1.
    mocap_id: mocap index (fixtures), else -1.
    joint_qpos_adr: qpos indices of articulation joints, in order.
    joint_names: their full names.
  """

  name: str
  type_name: str
  kind: str
  body_id: int
  geom_ids: tuple[int, ...]
  qpos_adr: int = -1
  mocap_id: int = -1
  joint_qpos_adr: tuple[int, ...] = ()
  joint_names: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class SiteInfo:
  """A predicate site: model id, half-size, owning entity (None for TargetZones)."""

  name: str
  site_id: int
  size: tuple[float, float, float]
  parent: str | None
  joint_names: tuple[str, ...] = ()  # articulation joint(s) that move this site (drawer regions)


@dataclasses.dataclass(frozen=True)
class Scene:
  """A compiled scene and the static tables predicates and init-state sampling need."""

  problem: ProblemSpec
  arena_kind: str
  mj_model: mujoco.MjModel
  entities: dict[str, EntityInfo]
  sites: dict[str, SiteInfo]
  object_models: dict[str, ObjectModel]
  surface_z: float

  @property
  def object_names(self) -> tuple[str, ...]:
    return self.problem.object_names

  @property
  def fixture_names(self) -> tuple[str, ...]:
    """Non-arena fixtures (mocap bodies), in BDDL order."""
    return tuple(f.name for f in self.problem.fixtures if self.entities[f.name].kind == "fixture")

  @property
  def state_size(self) -> int:
    """Width of an init-state row: nq, then (pos 3, quat 4) per mocap fixture."""
    return self.mj_model.nq + 7 * len(self.fixture_names)

  def contact_report(self) -> dict[str, int]:
    """Candidate geom pairs, the contact slots MJX-JAX computes for them, and the cap it keeps."""
    m = self.mj_model
    pairs = list(collision.candidate_pairs(m))
    slots = sum(_ncon(m, a, b) for a, b in pairs)
    return {"geom_pairs": len(pairs), "contact_slots": slots,
            "max_contact_points": min(slots, MAX_CONTACT_POINTS), "ngeom": m.ngeom, "nq": m.nq}


def _ncon(m: mujoco.MjModel, g1: int, g2: int) -> int:
  """Contacts MJX-JAX emits per pair for these geom types (collision_driver's `ncon`)."""
  from mujoco.mjx._src import collision_driver  # pylint: disable=import-outside-toplevel

  t1, t2 = sorted((int(m.geom_type[g1]), int(m.geom_type[g2])))
  fn = collision_driver._COLLISION_FUNC.get(  # pylint: disable=protected-access
    (collision_driver.GeomType(t1), collision_driver.GeomType(t2)))
  return getattr(fn, "ncon", 1) if fn is not None else 0


def structure_key(problem: ProblemSpec) -> tuple:
  """What the compiled model's layout depends on: problem class, entities, regions.

  All ten LIBERO-Spatial files share one key (only their init predicates differ), and so do the
  ten LIBERO-Goal files (only init, goal and language differ), so each suite shares one model.
  Goals decide which contacts the model keeps (`_prune_pairs`); `cached_scene` therefore builds one
  model per key from the goals and inits of the whole sibling group.
  """
  regions = tuple((r.full_name, r.ranges) for r in problem.regions)
  return (problem.problem, problem.fixtures, problem.objects, regions)


def _movers(problem: ProblemSpec) -> set[str]:
  """Objects a task moves: the first argument of each goal predicate, when it is an object."""
  return {p.args[0] for p in problem.goal if p.args[0] in problem.object_names}


def _related(problems, models) -> set[frozenset]:
  """Body pairs that some predicate of some problem puts in contact (`On a b`, `On/In a site`).

  A site stands for the body that carries it (a drawer region for its drawer body).
  """
  site_body = {}
  for model in models.values():
    site_body.update(model.site_bodies())
  out = set()
  for problem in problems:
    objs = set(problem.object_names)
    for p in problem.init + problem.goal:
      if p.name not in ("On", "In") or p.args[0] not in objs:
        continue
      other = p.args[1]
      if other in models:
        out.add(frozenset((p.args[0], other)))
      elif other in site_body:
        out.add(frozenset((p.args[0], site_body[other])))
  return out


def world_ranges(region, kind: str) -> tuple[float, float, float, float]:
  """World `(x_min, y_min, x_max, y_max)` of a region's first range: the BDDL numbers plus the
  arena's workspace offset (module docstring).

  Args:
    region: a `bddl.Region` with `:ranges`.
    kind: the arena kind (`PROBLEM_ARENAS[problem.problem]`).

  Raises:
    ValueError: the region has no ranges (the message names it).
  """
  if not region.ranges:
    raise ValueError(f"region {region.full_name!r} has no :ranges to place anything in")
  ox, oy = arena.workspace_offset(kind)
  x0, y0, x1, y1 = region.ranges[0]
  return x0 + ox, y0 + oy, x1 + ox, y1 + oy


def _zone_site(world, name, rng, surface_z):
  x0, y0, x1, y1 = rng
  world.add_site(name=name, type=mujoco.mjtGeom.mjGEOM_BOX,
                 size=[(x1 - x0) / 2, (y1 - y0) / 2, ZONE_HALF_Z],
                 pos=[(x0 + x1) / 2, (y0 + y1) / 2, surface_z - ZONE_BELOW_SURFACE],
                 rgba=[0, 0, 0, 0], group=collision.GROUP_COLLISION_ONLY)


def _nominal_pose(problem: ProblemSpec, name: str, surface_z: float):
  """A fixture's nominal pose: the centre of its init region and yaw interval."""
  region = placement_region(problem, name)  # `find_missing` checked there is one
  x0, y0, x1, y1 = world_ranges(region, PROBLEM_ARENAS[problem.problem])
  yaw = float(np.mean(region.yaw_rotation[0])) if region.yaw_rotation else 0.0
  return (0.5 * (x0 + x1), 0.5 * (y0 + y1), surface_z), yaw


def build_spec(problem: ProblemSpec, stack_from=()) -> tuple[mujoco.MjSpec, dict[str, ObjectModel]]:
  """The uncompiled scene spec of `problem` (see the module docstring).

  Args:
    problem: the parsed BDDL problem.
    stack_from: further problems with the same structure whose init predicates must keep their
      contacts (the Spatial files share one model but stack different objects).

  Returns:
    (spec, object models by instance name).

  Raises:
    MissingNamesError: (a `SceneError` and an `UnknownObjectTypeError`) before anything is built,
      listing every unknown problem class, type, site and unplaceable fixture at once.
  """
  missing = find_missing(problem)
  if missing:
    raise MissingNamesError(problem.source, missing)
  kind = PROBLEM_ARENAS[problem.problem]
  spec = arena.make_arena(kind)
  pos, quat, mounted = arena.robot_base_pose(kind)
  panda.add_panda(spec, pos, quat, mounted=mounted)
  surface = arena.table_top_z(kind)

  models: dict[str, ObjectModel] = {}
  for i, obj in enumerate(problem.objects):
    model = make_object(obj.type, obj.name)
    models[obj.name] = model
    # Reference pose (qpos0): in a row 0.5 m above the support, apart from each other. Every
    # initial state overrides it.
    model.add_to(spec, (-0.3 + 0.15 * i, 0.0, surface + 0.5))
  for fix in problem.fixtures:
    if fix.type in ARENA_FIXTURES:
      continue
    model = make_object(fix.type, fix.name)
    models[fix.name] = model
    p, yaw = _nominal_pose(problem, fix.name, surface)
    model.add_to(spec, p, (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)))

  arena_names = {f.name for f in problem.fixtures if f.type in ARENA_FIXTURES}
  for region in problem.regions:
    if region.target in arena_names:  # `find_missing` checked the other sites exist
      _zone_site(spec.worldbody, region.full_name, world_ranges(region, kind), surface)
  _prune_pairs(spec, (problem,) + tuple(stack_from), models, kind)
  if not any(n.name == "max_contact_points" for n in spec.numerics):
    spec.add_numeric(name="max_contact_points", data=[MAX_CONTACT_POINTS])
  return spec, models


def _is_robot(body_name: str) -> bool:
  return body_name.startswith(("robot0_", "gripper0_"))


def _prune_pairs(spec, problems, models, kind) -> None:
  """Adds `<exclude>`s for body pairs no task of this structure needs (module docstring).

  Kept (besides robot contacts, which collision categories decide):
  - an object's base layer and the arena support (table top or floor);
  - two objects' base layers when a predicate relates them or either is a mover (a goal's first
    argument); a mover's base and "body" layers against every other object's base/body layers;
  - an object's base and a fixture body when a predicate relates them (`On bowl top_side` relates
    the cabinet, `In bowl top_region` the top drawer), or the object is a mover and the body is
    the fixture's root (its shell, the stove block).
  Everything else between an object and a non-robot body is excluded; in the tabletop arena the
  floor plane (world body) is excluded from objects and the robot, which cannot reach it (so in
  every table arena).
  """
  movers = set().union(*(_movers(p) for p in problems))
  related = _related(problems, models)
  obj_layers, fix_bodies = {}, {}
  for name, model in models.items():
    if model.movable:
      obj_layers[name] = model.layer_bodies()
    else:
      fix_bodies[name] = [name] + [f"{name}_{a.name}" for a in model.articulations]

  def keep_obj_obj(a, la, b, lb):
    if "grip" in (la, lb):
      return False
    if a in movers or b in movers:
      return True
    return la == lb == "base" and frozenset((a, b)) in related

  excludes = []
  names = list(obj_layers)
  for i, a in enumerate(names):
    for la, ba in obj_layers[a].items():
      if arena.has_table(kind) or la != "base":
        excludes.append((ba, "world"))  # the floor plane
      if arena.has_table(kind) and la != "base":
        excludes.append((ba, arena.TABLE_BODY))
      for b in names[i + 1:]:
        for lb, bb in obj_layers[b].items():
          if not keep_obj_obj(a, la, b, lb):
            excludes.append((ba, bb))
      for f, bodies in fix_bodies.items():
        for fb in bodies:
          keep = la == "base" and (frozenset((a, fb)) in related or (a in movers and fb == f))
          if not keep:
            excludes.append((ba, fb))
  if arena.has_table(kind):
    excludes += [(b.name, "world") for b in spec.bodies if _is_robot(b.name)]
  for b1, b2 in dict.fromkeys(excludes):
    spec.add_exclude(bodyname1=b1, bodyname2=b2)


def _entity_table(problem: ProblemSpec, m: mujoco.MjModel, models) -> dict[str, EntityInfo]:
  out = {}
  subtree = lambda root: [b for b in range(m.nbody) if _is_descendant(m, b, root)]
  for e in problem.objects + problem.fixtures:
    if e.type in ARENA_FIXTURES:
      body = ARENA_FIXTURE_BODY[e.type]
      if body is None:
        geoms = (mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, arena.FLOOR_GEOM),)
        out[e.name] = EntityInfo(e.name, e.type, "arena", -1, geoms)
      else:
        bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
        geoms = tuple(g for g in range(m.ngeom) if m.geom_bodyid[g] == bid and m.geom_contype[g])
        out[e.name] = EntityInfo(e.name, e.type, "arena", bid, geoms)
      continue
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, e.name)
    bodies = set(subtree(bid))
    geoms = tuple(g for g in range(m.ngeom)
                  if m.geom_bodyid[g] in bodies and (m.geom_contype[g] or m.geom_conaffinity[g]))
    model = models[e.name]
    if model.movable:
      jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, model.free_joint_name)
      out[e.name] = EntityInfo(e.name, e.type, "object", bid, geoms,
                               qpos_adr=int(m.jnt_qposadr[jid]))
    else:
      jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in model.joint_names]
      out[e.name] = EntityInfo(
        e.name, e.type, "fixture", bid, geoms, mocap_id=int(m.body_mocapid[bid]),
        joint_qpos_adr=tuple(int(m.jnt_qposadr[j]) for j in jids), joint_names=model.joint_names)
  return out


def _is_descendant(m: mujoco.MjModel, body: int, root: int) -> bool:
  while body > 0:
    if body == root:
      return True
    body = int(m.body_parentid[body])
  return root == 0


def _site_table(problem: ProblemSpec, m: mujoco.MjModel, models) -> dict[str, SiteInfo]:
  out = {}
  for region in problem.regions:
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, region.full_name)
    parent = region.target if region.target in models else None
    joints = ()
    if parent is not None:
      body = int(m.site_bodyid[sid])
      joints = tuple(
        mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(m.njnt)
        if m.jnt_bodyid[j] == body and m.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE)
    size = tuple(float(s) for s in m.site_size[sid])
    out[region.full_name] = SiteInfo(region.full_name, sid, size, parent, joints)
  return out


def build_scene(problem: ProblemSpec, stack_from=()) -> Scene:
  """Builds and compiles the scene of `problem` (uncached; see `cached_scene`).

  Raises:
    MissingNamesError: see `build_spec`.
    ValueError: from `collision.check_categories` if a geom has no collision category.
  """
  spec, models = build_spec(problem, stack_from)
  m = spec.compile()
  collision.check_categories(m)
  return Scene(problem, PROBLEM_ARENAS[problem.problem], m, _entity_table(problem, m, models),
               _site_table(problem, m, models), models,
               arena.table_top_z(PROBLEM_ARENAS[problem.problem]))


@functools.lru_cache(maxsize=None)
def _cached(key, problems: tuple[ProblemSpec, ...]) -> Scene:
  del key
  return build_scene(problems[0], problems[1:])


def cached_scene(problem: ProblemSpec, siblings=()) -> Scene:
  """`build_scene` memoised on `structure_key`: problems that differ only in init share a model.

  Args:
    problem: the problem to build.
    siblings: every problem of the same suite; those with the same structure key contribute their
      init stackings, so the shared model is the same whichever task is built first.

  Returns:
    A `Scene` whose `problem` is the first of the group in `siblings` order (tasks must use their
    own `ProblemSpec` for init predicates and language).
  """
  key = structure_key(problem)
  group = tuple(p for p in siblings if structure_key(p) == key) or (problem,)
  return _cached(key, group)
