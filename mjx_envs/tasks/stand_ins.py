"""What a parsed BDDL problem names that `mjx_envs` cannot build, found before building anything.

  missing = find_missing(problem)   # falsy when the scene can be built
  missing.names()                   # every missing name, flat
  raise MissingNamesError(problem.source, missing)

`mjx_envs.tasks.scene.build_spec` calls `find_missing` first and raises one `MissingNamesError`
listing every gap (problem class without an arena, object / fixture types without a builder,
regions naming no site of their target, arena fixtures of another arena, fixtures without a
placement region), so a LIBERO file with unknown names never fails half-way through a build.
`python -m mjx_envs.bddl check` prints the same list per file.
"""

from __future__ import annotations

import dataclasses

from mjx_envs.bddl import ProblemSpec
from mjx_envs.objects import ARENA_FIXTURES, OBJECT_TYPES, UnknownObjectTypeError, make_object

# LIBERO problem class -> arena kind. LIBERO's kitchen arena has the tabletop's table (1.0 x 1.2 x
# 0.05 m, top at 0.90 m) and robot base (libero.md section 2), so it reuses the tabletop arena.
PROBLEM_ARENAS = {
  "LIBERO_Tabletop_Manipulation": "tabletop",
  "LIBERO_Floor_Manipulation": "floor",
  "LIBERO_Kitchen_Tabletop_Manipulation": "tabletop",
  "LIBERO_Living_Room_Tabletop_Manipulation": "living_room",
  "LIBERO_Study_Tabletop_Manipulation": "study",
}


class SceneError(ValueError):
  """A problem that parses but cannot be built (unknown arena, missing site, ...)."""


@dataclasses.dataclass(frozen=True)
class MissingNames:
  """Everything a parsed problem names that `mjx_envs` has no stand-in for (`find_missing`).

  Attributes:
    problem_class: the problem class when it has no arena, else None.
    types: object / fixture types without a builder, sorted.
    sites: regions without :ranges that name no site of their (buildable) target.
    arena_fixtures: arena fixtures (`table`, `floor`, ...) the problem class's arena lacks.
    unplaced: fixtures without an init `(On <fixture> <arena region with :ranges>)`.
  """

  problem_class: str | None = None
  types: tuple[str, ...] = ()
  sites: tuple[str, ...] = ()
  arena_fixtures: tuple[str, ...] = ()
  unplaced: tuple[str, ...] = ()

  def __bool__(self) -> bool:
    return bool(self.problem_class or self.types or self.sites or self.arena_fixtures
                or self.unplaced)

  def names(self) -> list[str]:
    """Every missing name in one flat list (problem class, types, sites, fixtures)."""
    head = [self.problem_class] if self.problem_class else []
    return head + list(self.types) + list(self.sites) + list(self.arena_fixtures) + list(
      self.unplaced)

  def describe(self) -> str:
    """One line per kind of gap, joined by '; '."""
    parts = []
    if self.problem_class:
      parts.append(f"problem class {self.problem_class!r} has no arena (known: "
                   f"{sorted(PROBLEM_ARENAS)})")
    if self.types:
      parts.append(f"unknown object type(s) {list(self.types)} (known types: "
                   f"{sorted(OBJECT_TYPES) + sorted(ARENA_FIXTURES)})")
    if self.sites:
      parts.append(f"region(s) {list(self.sites)} name no site of their target (and have no "
                   ":ranges); add the site to the object model")
    if self.arena_fixtures:
      parts.append(f"arena fixture(s) {list(self.arena_fixtures)} do not belong to this problem "
                   "class's arena")
    if self.unplaced:
      parts.append(f"fixture(s) {list(self.unplaced)} need an init '(On <fixture> <region>)' with "
                   ":ranges on the table or floor to be placed")
    return "; ".join(parts)


class MissingNamesError(SceneError, UnknownObjectTypeError):
  """A problem names things without a stand-in; raised once, listing all of them.

  It is both a `SceneError` and an `UnknownObjectTypeError` (whose `missing` lists the unknown
  types, possibly empty), so callers catching either keep working. `report` has the full list.
  """

  def __init__(self, source: str, report: MissingNames):
    self.report = report
    self.missing = list(report.types)
    Exception.__init__(self, f"{source}: cannot build the scene: {report.describe()}")


def placement_region(problem: ProblemSpec, name: str):
  """The arena region with :ranges of `(On <name> <region>)` in the init, or None."""
  for p in problem.init:
    if p.name == "On" and p.args[0] == name:
      try:
        region = problem.region(p.args[1])
      except KeyError:
        return None
      return region if region.ranges else None
  return None


def find_missing(problem: ProblemSpec) -> MissingNames:
  """Everything `build_spec` would lack, collected in one pass (nothing is compiled).

  Args:
    problem: a parsed problem.

  Returns:
    A `MissingNames`; falsy when the scene can be built.
  """
  kind = PROBLEM_ARENAS.get(problem.problem)
  types = sorted({e.type for e in problem.fixtures + problem.objects
                  if e.type not in OBJECT_TYPES and e.type not in ARENA_FIXTURES})
  arena_names = {f.name for f in problem.fixtures if f.type in ARENA_FIXTURES}
  wrong_arena = [f.name for f in problem.fixtures if f.type in ARENA_FIXTURES and kind is not None
                 and ARENA_FIXTURES[f.type] != kind and f.type != "floor"]
  sites = {}
  for e in problem.fixtures + problem.objects:
    if e.type in OBJECT_TYPES:
      sites[e.name] = set(make_object(e.type, e.name).site_names)
  bad_sites = [r.full_name for r in problem.regions
               if (r.target in arena_names and not r.ranges)
               or (r.target in sites and r.full_name not in sites[r.target])]
  unplaced = [f.name for f in problem.fixtures
              if f.type in OBJECT_TYPES and placement_region(problem, f.name) is None]
  return MissingNames(None if kind is not None else problem.problem, tuple(types),
                      tuple(bad_sites), tuple(wrong_arena), tuple(unplaced))
