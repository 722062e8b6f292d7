"""BDDL predicates in JAX, ported literally from LIBERO (libero.md section 3).

  goal = GoalChecker(scene, problem.goal)
  success = goal(mjx_data)                    # bool[]
  each = goal.each(PhysicsView.from_mjx(d))   # bool[n_predicates]

Semantics (positions are body origins, `xpos`; "contact" = any contact between the two entities'
collision geoms with `dist <= 0`):
- `On(A, B)`, B an object or fixture: `z_B <= z_A`, contact(A, B), `|xy_A - xy_B| < 0.03`.
- `On(A, S)`, S a site: `d = R_S (p_A - p_S)` (LIBERO multiplies by R, not R^T), with half-size `h`:
  `h_z - 0.005 < d_z < h_z + 0.10`, `|d_x| < h_x`, `|d_y| < h_y`, and contact(A, parent(S)) when S
  belongs to a fixture/object (table and floor regions have no parent: purely geometric).
- `In(A, S)`: `p_A` strictly inside `p_S +- |R_S h|`, the lower z bound lowered by 0.01 m (no
  contact needed).
- `Open`/`Close` of a drawer region use its own slide joint: open if `q < -0.14`, closed if `q > 0`;
  of a fixture: `Open` if any of its joints is open, `Close` if all are closed. A microwave door
  hinge is open if `q < -1.3`, closed if `q > -0.005`.
- `Turnon`/`Turnoff` of the stove knob hinge: on if `q >= 0.5`, off if `q < 0`.

Everything is evaluated from a `PhysicsView` (xpos, site_xpos, site_xmat, qpos, contact geom ids
and distances), so the same code runs on `mjx.Data` under jit/vmap and, eagerly, on C MuJoCo data
(used to validate generated initial states).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_envs.bddl import Predicate
from mjx_envs.tasks.scene import Scene

ON_XY_RADIUS = 0.03  # On(object, object): horizontal distance bound [m]
SITE_Z_BELOW = 0.005  # On(object, site): slack below the site's top face [m]
SITE_Z_ABOVE = 0.10  # On(object, site): height band above the site's top face [m]
IN_Z_SLACK = 0.01  # In(object, site): extra room below the site box [m]

# Articulation thresholds by joint kind (libero.md section 3, articulated_objects.py).
DRAWER_OPEN_BELOW = -0.14
DRAWER_CLOSED_ABOVE = 0.0
KNOB_ON_FROM = 0.5
KNOB_OFF_BELOW = 0.0
DOOR_OPEN_BELOW = -1.3
DOOR_CLOSED_ABOVE = -0.005
# Open/Close thresholds by joint kind: (open if q < first, closed if q > second).
OPEN_CLOSE = {"drawer": (DRAWER_OPEN_BELOW, DRAWER_CLOSED_ABOVE),
              "door": (DOOR_OPEN_BELOW, DOOR_CLOSED_ABOVE)}


@dataclasses.dataclass(frozen=True)
class PhysicsView:
  """The arrays predicates read. Leading batch axes are not supported (vmap instead).

  Attributes:
    xpos: [nbody, 3] body origins.
    site_xpos: [nsite, 3].
    site_xmat: [nsite, 3, 3] (or [nsite, 9]).
    qpos: [nq].
    contact_geom: [ncon, 2] geom ids.
    contact_dist: [ncon] signed distances (negative = penetration).
  """

  xpos: Any
  site_xpos: Any
  site_xmat: Any
  qpos: Any
  contact_geom: Any
  contact_dist: Any

  @classmethod
  def from_mjx(cls, d) -> "PhysicsView":
    """From `mjx.Data` (JAX implementation: contacts live in `d._impl.contact`)."""
    c = d._impl.contact  # pylint: disable=protected-access
    return cls(d.xpos, d.site_xpos, d.site_xmat, d.qpos, c.geom, c.dist)

  @classmethod
  def from_mujoco(cls, d: mujoco.MjData) -> "PhysicsView":
    """From C `mujoco.MjData` after `mj_forward`/`mj_step` (numpy copies)."""
    n = d.ncon
    geom = np.array(d.contact.geom[:n], np.int32).reshape(n, 2)
    return cls(np.array(d.xpos), np.array(d.site_xpos), np.array(d.site_xmat), np.array(d.qpos),
               geom, np.array(d.contact.dist[:n]))


class PredicateError(ValueError):
  """A predicate that cannot be evaluated on this scene (wrong argument kinds, unknown joint)."""


def joint_kind(name: str) -> str:
  """"drawer", "door" or "knob", from the articulation joint's name (`mjx_envs.objects`)."""
  if name.endswith("_level"):
    return "drawer"
  if name.endswith("knob_joint"):
    return "knob"
  if name.endswith("door_joint"):
    return "door"
  raise PredicateError(f"joint {name!r} has no Open/Close/Turnon/Turnoff thresholds")


class GoalChecker:
  """Compiles predicates against a scene once; evaluating them is pure JAX.

  Args:
    scene: the compiled scene.
    predicates: the predicates to AND (usually `problem.goal`).
    source: name for error messages.

  Raises:
    PredicateError: an argument that is neither an entity nor a site of the scene, a predicate
      applied to the wrong kind of argument (e.g. `In` with an object as the region).
  """

  def __init__(self, scene: Scene, predicates: Sequence[Predicate], source: str = ""):
    m = scene.mj_model
    self._n_entities = len(scene.entities)
    names = list(scene.entities)
    self._index = {n: i for i, n in enumerate(names)}
    # geom -> entity index (-1: robot, world or visual geoms).
    owner = np.full(m.ngeom, -1, np.int32)
    for n, e in scene.entities.items():
      owner[list(e.geom_ids)] = self._index[n]
    self._owner = owner
    self._fns = [self._compile(scene, p, source or scene.problem.source) for p in predicates]
    self.predicates = tuple(predicates)

  def _body(self, scene, name, p, source):
    e = scene.entities.get(name)
    if e is None or e.body_id < 0:
      raise PredicateError(f"{source}: {p.name}{p.args}: {name!r} is not an object or fixture "
                           "with a body")
    return e.body_id

  def _compile(self, scene: Scene, p: Predicate, source: str):
    args = p.args
    if p.name == "On":
      a = self._body(scene, args[0], p, source)
      ia = self._index[args[0]]
      if args[1] in scene.entities:
        b = self._body(scene, args[1], p, source)
        ib = self._index[args[1]]
        return lambda v: self._on_object(v, a, b, ia, ib)
      site = scene.sites.get(args[1])
      if site is None:
        raise PredicateError(f"{source}: On{args}: {args[1]!r} is neither an entity nor a site")
      ip = -1 if site.parent is None else self._index[site.parent]
      size = np.asarray(site.size, np.float32)
      return lambda v: self._on_site(v, a, site.site_id, size, ia, ip)
    if p.name == "In":
      a = self._body(scene, args[0], p, source)
      site = scene.sites.get(args[1])
      if site is None:
        raise PredicateError(f"{source}: In{args}: the region must be a site (e.g. "
                             f"'basket_1_contain_region'), got {args[1]!r}")
      size = np.asarray(site.size, np.float32)
      return lambda v: self._in_site(v, a, site.site_id, size)
    # Articulation predicates: a drawer/knob site uses its own joint(s), a fixture all of its own.
    target = args[0]
    if target in scene.sites and scene.sites[target].joint_names:
      joints = scene.sites[target].joint_names
    elif target in scene.entities and scene.entities[target].joint_names:
      joints = scene.entities[target].joint_names
    else:
      raise PredicateError(f"{source}: {p.name}({target}): {target!r} has no articulation joint")
    adr = np.array([m_qposadr(scene.mj_model, j) for j in joints], np.int32)
    kinds = [joint_kind(j) for j in joints]
    if p.name in ("Open", "Close") and not set(kinds) <= set(OPEN_CLOSE):
      raise PredicateError(f"{source}: {p.name}({target}) needs drawer or door joints, got "
                           f"{joints}")
    if p.name in ("Turnon", "Turnoff") and set(kinds) != {"knob"}:
      raise PredicateError(f"{source}: {p.name}({target}) needs a knob joint, got {joints}")
    if p.name in ("Open", "Close"):
      open_below = np.array([OPEN_CLOSE[k][0] for k in kinds], np.float32)
      closed_above = np.array([OPEN_CLOSE[k][1] for k in kinds], np.float32)
    if p.name == "Open":
      return lambda v: jnp.any(v.qpos[adr] < open_below)
    if p.name == "Close":
      return lambda v: jnp.all(v.qpos[adr] > closed_above)
    if p.name == "Turnon":
      return lambda v: jnp.any(v.qpos[adr] >= KNOB_ON_FROM)
    return lambda v: jnp.all(v.qpos[adr] < KNOB_OFF_BELOW)

  # ---- primitive checks ------------------------------------------------------------------------

  def contact(self, v: PhysicsView, ia: int, ib: int):
    """bool[]: any touching or penetrating contact between entities `ia` and `ib`."""
    geom = jnp.asarray(v.contact_geom)
    if geom.shape[0] == 0:
      return jnp.zeros((), bool)
    owner = jnp.asarray(self._owner)
    o1, o2 = owner[geom[:, 0]], owner[geom[:, 1]]
    hit = ((o1 == ia) & (o2 == ib)) | ((o1 == ib) & (o2 == ia))
    return jnp.any(hit & (jnp.asarray(v.contact_dist) <= 0.0))

  def _on_object(self, v, a, b, ia, ib):
    pa, pb = v.xpos[a], v.xpos[b]
    close = jnp.linalg.norm(pa[:2] - pb[:2]) < ON_XY_RADIUS
    return (pb[2] <= pa[2]) & self.contact(v, ia, ib) & close

  def _site_frame(self, v, s):
    return jnp.reshape(jnp.asarray(v.site_xmat)[s], (3, 3)), jnp.asarray(v.site_xpos)[s]

  def _on_site(self, v, a, s, size, ia, ip):
    rot, ps = self._site_frame(v, s)
    delta = rot @ (jnp.asarray(v.xpos)[a] - ps)  # LIBERO: R, not R^T
    ok = ((size[2] - SITE_Z_BELOW < delta[2]) & (delta[2] < size[2] + SITE_Z_ABOVE)
          & jnp.all(jnp.abs(delta[:2]) < size[:2]))
    if ip >= 0:
      ok = ok & self.contact(v, ia, ip)
    return ok

  def _in_site(self, v, a, s, size):
    rot, ps = self._site_frame(v, s)
    half = jnp.abs(rot @ size)  # LIBERO rotates the half-size vector itself
    lo = (ps - half).at[2].add(-IN_Z_SLACK)
    hi = ps + half
    p = jnp.asarray(v.xpos)[a]
    return jnp.all(p > lo) & jnp.all(p < hi)

  # ---- evaluation ------------------------------------------------------------------------------

  def each(self, v: PhysicsView):
    """bool[n_predicates], one entry per predicate."""
    if not self._fns:
      return jnp.zeros((0,), bool)
    return jnp.stack([jnp.asarray(f(v), bool) for f in self._fns])

  def __call__(self, data) -> Any:
    """bool[]: the conjunction over `mjx.Data` (what LIBERO's `_check_success` computes)."""
    return jnp.all(self.each(PhysicsView.from_mjx(data)))

  def check_view(self, v: PhysicsView):
    """bool[]: the conjunction over a `PhysicsView`."""
    return jnp.all(self.each(v))


def m_qposadr(m: mujoco.MjModel, joint: str) -> int:
  jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)
  if jid < 0:
    raise PredicateError(f"the model has no joint {joint!r}")
  return int(m.jnt_qposadr[jid])
