"""Declarative object models: primitives, sites and articulations that add themselves to an MjSpec.

An `ObjectModel` describes one LIBERO object or fixture as a handful of primitive geoms (box,
sphere, capsule; cylinders only as VISUAL geoms, because MJX-JAX has no cylinder-box pair and
supports, fixtures and most objects are boxes), the sites that predicates read (e.g.
`wooden_cabinet_1_top_side`) and any articulated parts (drawers, a stove knob).
`ObjectModel.add_to(spec, pos, quat)` writes it into a `mujoco.MjSpec`:

- the root body is named after the instance (`plate_1`); movable objects get a free joint
  `<name>_joint0` (robosuite's naming), fixtures are mocap bodies so that their pose can be part of
  each initial state (libero.md section 6.3) while all worlds share one compiled model;
- geom `<name>_g<i>`, site `<name>_<site>` and joint `<name>_<joint>` names;
- every geom gets an explicit collision category (`mjx_envs.collision`): collision geoms of movable
  objects are OBJECT, those of fixtures and their articulated parts are STATIC (static parts meet
  only movables and the gripper), render-only geoms are VISUAL;
- rendered geoms are in group 0, hidden collision proxies in group 3 (renderer contract);
- a movable object's mass is spread over its collision geoms by volume (`density` or `mass`), and
  render-only geoms carry no mass, so inertia comes from the collision shape (robosuite's
  `inertiagrouprange="0 0"` does the same);
- collision geoms of a movable object come in three layers, each on its own body so that scenes
  can exclude contacts per body pair (`mjx_envs.tasks.scene`): "base" geoms on the root body touch
  supports and other objects; "body" geoms (welded child `<name>_body`: basket walls, bottle
  necks) touch other objects and the robot but never the support the object stands on; "grip"
  geoms (welded child `<name>_grip`: a bowl's rim) touch only the robot. The layers are a contact
  budget: MJX pays for every candidate pair, and most pairs can never meet in these tasks.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco

from mjx_envs import collision

# LIBERO's friction for every object and fixture geom (libero.md section 9).
FRICTION = (0.95, 0.3, 0.1)
# Contact softness: MuJoCo's defaults, not LIBERO's stiff (0.001, 1) / (0.998, 0.998, 0.001). With
# LIBERO's values a bowl resting on the plate penetrates ~2e-7 m, below what MJX's float32 box-box
# test resolves, and with the arena's 4 Newton iterations the contact flickers on and off every few
# substeps (so would `On`, which needs contact). The defaults rest at ~3e-4 m, steadily detected.
# Measured alternatives: solref 0.01 flickers 4% of substeps; solimp (0.95, 0.99) rests steadily
# but made grasps in full scenes blow up (NaN) under MJX.
SOLREF = (0.02, 1.0)
SOLIMP = (0.9, 0.95, 0.001, 0.5, 2.0)
# HOPE objects: LIBERO's density, and a mass floor (see `mjx_envs.objects.groceries._mass`).
HOPE_DENSITY = 100.0
HOPE_MIN_MASS = 0.1
# robosuite gives every object free joint this damping.
FREE_JOINT_DAMPING = 0.0005

_TYPES = {
  "box": mujoco.mjtGeom.mjGEOM_BOX,
  "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
  "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
  "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
  "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
}
# Geom types a collision geom may have: supports, fixtures and most objects are boxes, and MJX-JAX
# has no cylinder-box / ellipsoid-box pair. (The gripper's pads and hand are capsules.)
_COLLIDING_TYPES = ("box", "sphere", "capsule")
LAYERS = ("base", "body", "grip")


def yaw_quat(yaw: float) -> tuple[float, float, float, float]:
  """Quaternion (w, x, y, z) of a rotation by `yaw` radians about +z."""
  return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


@dataclasses.dataclass(frozen=True)
class Geom:
  """One primitive of an object.

  Attributes:
    type: "box", "sphere", "capsule", "cylinder" or "ellipsoid".
    size: MuJoCo size (half-extents for a box; radius [, half-length] otherwise).
    pos: position in the owning body's frame (m).
    rgba: colour.
    collide: True for a collision geom (category from the owner), False for render-only.
    visible: rendered (group 0) or a hidden collision proxy (group 3).
    quat: orientation (w, x, y, z) in the owning body's frame.
    layer: contact layer of a movable object's collision geom, see the module docstring.
  """

  type: str
  size: tuple[float, ...]
  pos: tuple[float, float, float]
  rgba: tuple[float, float, float, float]
  collide: bool = True
  visible: bool = True
  quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
  layer: str = "base"

  def __post_init__(self):
    if self.layer not in LAYERS:
      raise ValueError(f"geom layer {self.layer!r} is not one of {LAYERS}")
    if self.type not in _TYPES:
      raise ValueError(f"geom type {self.type!r} is not one of {sorted(_TYPES)}")
    if self.collide and self.type not in _COLLIDING_TYPES:
      raise ValueError(f"a colliding geom must be one of {_COLLIDING_TYPES} (MJX has no "
                       f"cylinder-box or ellipsoid-box pair), got {self.type!r}")
    if not self.collide and not self.visible:
      raise ValueError("a geom that neither collides nor renders is useless")

  def volume(self) -> float:
    s = self.size
    if self.type == "box":
      return 8 * s[0] * s[1] * s[2]
    if self.type == "sphere":
      return 4 / 3 * math.pi * s[0] ** 3
    if self.type == "capsule":
      return math.pi * s[0] ** 2 * (2 * s[1]) + 4 / 3 * math.pi * s[0] ** 3
    if self.type == "cylinder":
      return math.pi * s[0] ** 2 * 2 * s[1]
    return 4 / 3 * math.pi * s[0] * s[1] * s[2]


@dataclasses.dataclass(frozen=True)
class Site:
  """A predicate site, e.g. `top_side`; added as `<instance>_<name>`.

  Attributes:
    name: local name; the full name is `<instance>_<name>` (LIBERO's region naming).
    pos: position in the owning body's frame.
    size: box half-extents (m), what `On`/`In` compare against.
    quat: orientation in the owning body's frame.
  """

  name: str
  pos: tuple[float, float, float]
  size: tuple[float, float, float]
  quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class Articulation:
  """A moving part of a fixture: a child body with one slide or hinge joint.

  Attributes:
    name: body suffix (`<instance>_<name>`).
    joint: joint suffix (`<instance>_<joint>`), e.g. `top_level`.
    joint_type: "slide" or "hinge".
    axis: joint axis in the fixture frame.
    range: joint limits.
    damping: joint damping.
    geoms: the part's geoms (collision geoms are STATIC category).
    sites: sites attached to the part (a drawer's `top_region` moves with it).
    mass: the part's mass (kg); LIBERO uses 3 kg for drawers and the knob.
    pos: body origin in the fixture frame.
    region_sites: names of `sites` that stand for this joint in Open/Close predicates.
  """

  name: str
  joint: str
  joint_type: str
  axis: tuple[float, float, float]
  range: tuple[float, float]
  damping: float
  geoms: tuple[Geom, ...]
  sites: tuple[Site, ...] = ()
  mass: float = 3.0
  pos: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class ObjectModel:
  """One object or fixture instance, ready to be added to an MjSpec.

  Attributes:
    type_name: the BDDL type (`akita_black_bowl`).
    name: the instance name (`akita_black_bowl_1`), also the root body name.
    movable: free joint (object) or mocap fixture.
    geoms: root-body geoms.
    sites: root-body sites.
    articulations: moving parts (fixtures only).
    mass: total mass of a movable object (kg), spread over collision geoms by volume.
    radius: horizontal radius of the object's base (m): sampled placements keep the base circles
      of objects on the same support apart, and keep the base inside support sites.
    bottom_z: height of the lowest point above the body origin (<= 0 when the origin is at the
      centre): a resting object's origin is `-bottom_z` above its support.
    top_z: height of the highest point above the origin; what a stacked object rests on.
    yaw_range: `(lo, hi)` [rad] of the yaw the initial-state sampler draws for a movable object,
      in this model's frame: LIBERO's per-object `rotation` turned into the yaw its placement
      samplers produce (see `mjx_envs.tasks.init_states`), for stand-ins whose facing matters (a
      mug's handle). None: placed at yaw 0 without a draw, which keeps the shipped states of the
      suites whose objects have none (LIBERO-Spatial/-Object/-Goal, referring) as they are.
    contact_priority: MuJoCo geom `priority` of every collision geom. In a contact of geoms with
      unequal priorities the higher one's friction, solref and solimp govern (instead of the
      pair's maximum / mix). The groceries and the basket take 1 so that their own friction, not
      the finger pads' 2 (`robot.panda_params.PAD_FRICTION`), governs a pinch: with friction 2,
      LIBERO's elliptic cones and impratio 20, MJX-JAX's float32 Newton step injects energy into a
      pinched 0.1 kg box and flings it.
  """

  type_name: str
  name: str
  movable: bool
  geoms: tuple[Geom, ...]
  sites: tuple[Site, ...] = ()
  articulations: tuple[Articulation, ...] = ()
  mass: float = 0.0
  radius: float = 0.0
  bottom_z: float = 0.0
  top_z: float = 0.0
  yaw_range: tuple[float, float] | None = None
  contact_priority: int = 0

  def __post_init__(self):
    if self.yaw_range is not None and (not self.movable or self.yaw_range[0] > self.yaw_range[1]):
      raise ValueError(f"{self.name}: yaw_range {self.yaw_range} needs a movable object and "
                       "lo <= hi")
    if self.movable and self.articulations:
      raise ValueError(f"{self.name}: movable objects cannot have articulations")
    if self.movable and self.mass <= 0:
      raise ValueError(f"{self.name}: a movable object needs a positive mass")
    if not any(g.collide for g in self.geoms):
      raise ValueError(f"{self.name}: needs at least one collision geom")

  @property
  def site_names(self) -> tuple[str, ...]:
    """Full names of every site, root and articulated."""
    names = [f"{self.name}_{s.name}" for s in self.sites]
    for a in self.articulations:
      names += [f"{self.name}_{s.name}" for s in a.sites]
    return tuple(names)

  @property
  def joint_names(self) -> tuple[str, ...]:
    """Full names of the articulation joints (not the free joint), in qpos order."""
    return tuple(f"{self.name}_{a.joint}" for a in self.articulations)

  @property
  def free_joint_name(self) -> str:
    return f"{self.name}_joint0"

  def footprint(self, yaw: float = 0.0) -> tuple[float, float]:
    """Half-extents (x, y) of the box around every geom, centred on the origin.

    Args:
      yaw: the object's yaw [rad]; the result is the world-axis box around the turned footprint
        (at 0, the object-frame box itself).
    """
    hx = hy = 0.0
    for g in self.geoms:
      ex, ey = _xy_extent(g)
      hx = max(hx, abs(g.pos[0]) + ex)
      hy = max(hy, abs(g.pos[1]) + ey)
    if yaw == 0.0:
      return hx, hy
    c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
    return c * hx + s * hy, s * hx + c * hy

  def layer_bodies(self) -> dict[str, str]:
    """Body name of each contact layer the object uses ("base" is the root body)."""
    out = {"base": self.name}
    for layer in LAYERS[1:]:
      if any(g.collide and g.layer == layer for g in self.geoms):
        out[layer] = f"{self.name}_{layer}"
    return out

  def site_bodies(self) -> dict[str, str]:
    """Full site name -> name of the body carrying it (a drawer region moves with its drawer)."""
    out = {f"{self.name}_{s.name}": self.name for s in self.sites}
    for a in self.articulations:
      out.update({f"{self.name}_{s.name}": f"{self.name}_{a.name}" for s in a.sites})
    return out

  def add_to(self, spec: mujoco.MjSpec, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> mujoco.MjsBody:
    """Adds the object to `spec.worldbody` at `pos` / `quat` (w, x, y, z).

    For a fixture `pos`/`quat` is the nominal mocap pose (every world may override it through
    `mocap_pos`/`mocap_quat`); for an object it is the free joint's reference pose.

    Returns:
      The root body.
    """
    body = spec.worldbody.add_body(name=self.name, pos=list(pos), quat=list(quat))
    if self.movable:
      body.add_freejoint(name=self.free_joint_name)
      body.first_joint().damping = [FREE_JOINT_DAMPING, 0.0, 0.0]
      cat = collision.Category.OBJECT
      vol = sum(g.volume() for g in self.geoms if g.collide)
      density = self.mass / vol
    else:
      body.mocap = True
      cat = collision.Category.STATIC
      density = 0.0
    counter = [0]
    layers = {"base": body}
    for layer, name in self.layer_bodies().items():
      if layer != "base":
        layers[layer] = body.add_body(name=name)  # welded: same rigid body, own exclusions
    for g in self.geoms:
      target = layers[g.layer] if (g.collide and self.movable) else body
      self._add_geoms(target, (g,), cat, density, counter)
    self._add_sites(body, self.sites)
    for art in self.articulations:
      child = body.add_body(name=f"{self.name}_{art.name}", pos=list(art.pos))
      child.explicitinertial = True
      child.mass = art.mass
      # Only the mass matters along a slide; a small isotropic inertia keeps hinges responsive.
      child.inertia = [1e-3, 1e-3, 1e-3]
      jtype = (mujoco.mjtJoint.mjJNT_SLIDE if art.joint_type == "slide"
               else mujoco.mjtJoint.mjJNT_HINGE)
      # Ranges are radians here; a spec compiled with `degree` on (MuJoCo's default; the arenas
      # turn it off) would read a hinge range as degrees.
      rng = list(art.range)
      if art.joint_type == "hinge" and spec.compiler.degree:
        rng = [math.degrees(r) for r in rng]
      child.add_joint(name=f"{self.name}_{art.joint}", type=jtype, axis=list(art.axis),
                      range=rng, limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                      damping=[art.damping, 0.0, 0.0])
      self._add_geoms(child, art.geoms, collision.Category.STATIC, 0.0, counter)
      self._add_sites(child, art.sites)
    return body

  def _add_geoms(self, body, geoms, category, density, counter):
    for g in geoms:
      mg = body.add_geom(name=f"{self.name}_g{counter[0]}", type=_TYPES[g.type],
                         size=list(g.size) + [0.0] * (3 - len(g.size)), pos=list(g.pos),
                         quat=list(g.quat), rgba=list(g.rgba))
      counter[0] += 1
      collision.apply(mg, category if g.collide else collision.Category.VISUAL)
      mg.group = collision.GROUP_VISIBLE if g.visible else collision.GROUP_COLLISION_ONLY
      mg.friction = list(FRICTION)
      mg.solref = list(SOLREF)
      mg.solimp = list(SOLIMP)
      mg.priority = self.contact_priority
      # Render-only geoms and fixture geoms carry no mass (fixtures are mocap or explicit).
      mg.density = density if g.collide else 0.0

  def _add_sites(self, body, sites):
    for s in sites:
      body.add_site(name=f"{self.name}_{s.name}", type=mujoco.mjtGeom.mjGEOM_BOX,
                    size=list(s.size), pos=list(s.pos), quat=list(s.quat), rgba=[0, 0, 0, 0],
                    group=collision.GROUP_COLLISION_ONLY)


def _xy_extent(g: Geom) -> tuple[float, float]:
  """Half-extents in x and y of a geom's bounding box in its owner's frame."""
  w, x, y, z = g.quat
  rot = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]]
  s = g.size
  if g.type == "box":
    half = s[:3]
  elif g.type == "sphere":
    return s[0], s[0]
  elif g.type in ("capsule", "cylinder"):
    # A segment of half-length s[1] along the local z axis, swept by radius s[0].
    return (abs(rot[0][2]) * s[1] + s[0], abs(rot[1][2]) * s[1] + s[0])
  else:
    half = s[:3]
  return (sum(abs(rot[0][k]) * half[k] for k in range(3)),
          sum(abs(rot[1][k]) * half[k] for k in range(3)))


def box(half, pos, rgba, **kw) -> Geom:
  """Shorthand for a box `Geom` with half-extents `half`."""
  return Geom("box", tuple(half), tuple(pos), tuple(rgba), **kw)


def quat_mul(a, b) -> tuple[float, float, float, float]:
  """Hamilton product of two (w, x, y, z) quaternions."""
  aw, ax, ay, az = a
  bw, bx, by, bz = b
  return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
          aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def ring_walls(n: int, r_bottom: float, r_top: float, z0: float, z1: float, thickness: float,
               rgba, colliding_every: int = 2) -> tuple[Geom, ...]:
  """Walls forming a regular n-gon that flares from `r_bottom` to `r_top` (a bowl's side).

  All n walls render (boxes); every `colliding_every`-th one also gets a hidden box on its centre
  plane in the "grip" layer: that is where a gripper pinches the rim. The grip layer meets only the
  robot, whose collision geoms are capsules (`mjx_envs.robot.panda`), so each pair is MJX's
  analytic capsule-box (2 contact slots): a pad capsule parallel to the wall touches it at both
  ends of its segment, a couple that keeps the pinched bowl from pivoting. (These were capsules
  while the pads were boxes; a capsule pad on a capsule wall makes one contact only.)

  Args:
    n: number of sides.
    r_bottom: apothem (axis to wall middle) at height `z0` (m).
    r_top: apothem at height `z1` (m).
    z0: height of the bottom edge.
    z1: height of the top edge (the rim).
    thickness: wall thickness (m).
    rgba: colour.
    colliding_every: every k-th wall gets a collision box.

  Returns:
    `n` render-only boxes (wall 0 facing +x, counter-clockwise) and the grip boxes.
  """
  tilt = math.atan2(r_top - r_bottom, z1 - z0)
  half_h = 0.5 * math.hypot(r_top - r_bottom, z1 - z0)
  r_mid, z_mid = 0.5 * (r_bottom + r_top), 0.5 * (z0 + z1)
  half_w = r_top * math.tan(math.pi / n) + thickness / 2
  tilt_q = (math.cos(tilt / 2), 0.0, math.sin(tilt / 2), 0.0)  # about the wall's tangent (y)
  walls, grips = [], []
  # 1 mm thicker than the drawn wall on each side (as the capsules were); half the wall's width,
  # which leaves +-1 cm of tangential slack for the pads and keeps clear of the wall's corners.
  grip_half = (thickness / 2 + 0.001, 0.5 * half_w, half_h)
  for i in range(n):
    a = 2 * math.pi * i / n
    pos = (r_mid * math.cos(a), r_mid * math.sin(a), z_mid)
    quat = quat_mul(yaw_quat(a), tilt_q)
    walls.append(box((thickness / 2, half_w, half_h), pos, rgba, collide=False, quat=quat))
    if i % colliding_every == 0:
      grips.append(Geom("box", grip_half, pos, rgba, visible=False, quat=quat, layer="grip"))
  return tuple(walls + grips)
