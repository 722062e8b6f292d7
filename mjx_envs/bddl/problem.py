"""BDDL problem parser: LIBERO `bddl_files` syntax -> frozen `ProblemSpec`.

Grammar (what LIBERO's files use; sections may come in any order, each at most once):

  (define (problem <ProblemClass>)
    (:domain robosuite)
    (:language <words ...>)
    (:regions (<region> (:target <entity>) [(:ranges ((x0 y0 x1 y1) ...))]
                        [(:yaw_rotation ((lo hi) ...))] [(:rgba (r g b a))]) ...)
    (:fixtures <name ...> - <type> ...)
    (:objects <name ...> - <type> ...)
    (:obj_of_interest <name ...>)
    (:init (<Predicate> <arg ...>) ...)
    (:goal (And (<Predicate> <arg ...>) ...)))

A region `r` with `(:target t)` is referred to elsewhere as `t_r` (e.g. `main_table_plate_region`,
`wooden_cabinet_1_top_side`); that is LIBERO's naming rule. Predicate names are matched
case-insensitively (LIBERO lower-cases them) and stored in the canonical spelling of
`PREDICATE_ARITY`.

LIBERO's own files need two tolerances, which the parser grants:
- a region may target a name that no section declares: every LIBERO-Goal file lists
  `(right_region (:target bowl_drainer_1))` without a `bowl_drainer_1`. Such a region is kept in
  `ProblemSpec.unbound_regions` (out of `regions`, so scenes never build it) as long as nothing
  refers to it; a predicate that does is an error that names the unbound region;
- `(:obj_of_interest ...)` may list region full names (`wooden_cabinet_1_middle_region`) as well
  as fixtures and objects.
"""

from __future__ import annotations

import dataclasses
import os
import re

from mjx_envs.bddl.sexpr import Atom, BDDLError, Node, SList, read

# Canonical predicate spelling -> number of arguments. `Turnon`/`Turnoff` are LIBERO's spellings.
PREDICATE_ARITY = {
  "On": 2,
  "In": 2,
  "Open": 1,
  "Close": 1,
  "Turnon": 1,
  "Turnoff": 1,
}
_CANONICAL = {k.lower(): k for k in PREDICATE_ARITY}

_SECTIONS = (
  ":domain", ":language", ":regions", ":fixtures", ":objects", ":obj_of_interest", ":init",
  ":goal",
)
_REQUIRED = (":domain", ":language", ":objects", ":init", ":goal")


@dataclasses.dataclass(frozen=True)
class Region:
  """A named placement region or a reference to a site of a fixture/object.

  Attributes:
    name: the local name in `(:regions ...)`, e.g. `plate_region` or `top_side`.
    target: the entity it belongs to, e.g. `main_table`, `floor` or `wooden_cabinet_1`.
    ranges: `(x_min, y_min, x_max, y_max)` boxes in the target's frame (metres); empty for
      site references such as `(top_side (:target wooden_cabinet_1))`.
    yaw_rotation: `(lo, hi)` yaw intervals in radians (one per range, LIBERO allows several).
    rgba: optional display colour.
  """

  name: str
  target: str
  ranges: tuple[tuple[float, float, float, float], ...] = ()
  yaw_rotation: tuple[tuple[float, float], ...] = ()
  rgba: tuple[float, float, float, float] | None = None

  @property
  def full_name(self) -> str:
    """The name predicates use: `<target>_<name>`."""
    return f"{self.target}_{self.name}"


@dataclasses.dataclass(frozen=True)
class Entity:
  """A fixture or object declaration `name - type`."""

  name: str
  type: str


@dataclasses.dataclass(frozen=True)
class Predicate:
  """One predicate application, e.g. `(On akita_black_bowl_1 plate_1)`.

  Attributes:
    name: canonical spelling (a key of `PREDICATE_ARITY`).
    args: entity or region full names.
    line: line of its opening parenthesis in the source (for error messages downstream).
    col: column of its opening parenthesis.
  """

  name: str
  args: tuple[str, ...]
  line: int = 0
  col: int = 0


@dataclasses.dataclass(frozen=True)
class ProblemSpec:
  """A parsed BDDL problem.

  Attributes:
    problem: the problem class, e.g. `LIBERO_Tabletop_Manipulation`.
    domain: `robosuite` for every LIBERO file.
    language: the `(:language ...)` instruction (what LIBERO's `env.language_instruction` gives).
    regions: every region, in file order.
    fixtures: fixtures in file order (no free joint).
    objects: movable objects in file order; this order fixes the free-joint qpos layout.
    obj_of_interest: names listed in `(:obj_of_interest ...)`.
    init: initial-placement predicates.
    goal: goal predicates; success is their conjunction.
    source: where the text came from (path or `<string>`).
    unbound_regions: regions whose target is declared nowhere and which nothing refers to (LIBERO
      leaves such leftovers in its files, see the module docstring); never built.
  """

  problem: str
  domain: str
  language: str
  regions: tuple[Region, ...]
  fixtures: tuple[Entity, ...]
  objects: tuple[Entity, ...]
  obj_of_interest: tuple[str, ...]
  init: tuple[Predicate, ...]
  goal: tuple[Predicate, ...]
  source: str = "<string>"
  unbound_regions: tuple[Region, ...] = ()

  def region(self, full_name: str) -> Region:
    """Returns the region called `<target>_<name>`; raises KeyError listing the known ones."""
    for r in self.regions:
      if r.full_name == full_name:
        return r
    raise KeyError(f"{self.source}: no region {full_name!r}; known: "
                   f"{sorted(r.full_name for r in self.regions)}")

  def entity(self, name: str) -> Entity:
    """Returns the fixture or object called `name`."""
    for e in self.fixtures + self.objects:
      if e.name == name:
        return e
    raise KeyError(f"{self.source}: no fixture or object {name!r}")

  @property
  def object_names(self) -> tuple[str, ...]:
    return tuple(o.name for o in self.objects)


def language_from_filename(path: str) -> str:
  """LIBERO's `task.language`: the file name with `_` -> ` ` and any `SCENEn_` prefix dropped.

  Args:
    path: a path or bare name, with or without `.bddl`.

  Returns:
    e.g. `pick up the black bowl next to the plate and place it on the plate`.
  """
  stem = os.path.basename(path)
  if stem.endswith(".bddl"):
    stem = stem[: -len(".bddl")]
  stem = re.sub(r"^[A-Z_]*SCENE\d+_", "", stem)
  return stem.replace("_", " ")


# ----------------------------------------------------------------------------------------------
# Parsing helpers. Each takes the source name for error messages.


def _atom(node: Node, source: str, what: str) -> str:
  if not isinstance(node, Atom):
    raise BDDLError(source, f"expected {what}, found a list {node}", node.line, node.col)
  return node.text


def _number(node: Node, source: str, what: str) -> float:
  text = _atom(node, source, what)
  try:
    return float(text)
  except ValueError:
    raise BDDLError(source, f"expected {what} (a number), found {text!r}", node.line,
                    node.col) from None


def _number_row(node: Node, n: int, source: str, what: str) -> tuple[float, ...]:
  if not isinstance(node, SList) or len(node.items) != n:
    got = f"{len(node.items)} items" if isinstance(node, SList) else repr(str(node))
    raise BDDLError(source, f"expected {what}: a list of {n} numbers, found {got}", node.line,
                    node.col)
  return tuple(_number(x, source, what) for x in node.items)


def _rows(node: SList, n: int, source: str, what: str) -> tuple[tuple[float, ...], ...]:
  """Parses `(:key ((a b ..) (a b ..)))`, LIBERO's doubly-wrapped row lists."""
  if len(node.items) != 2 or not isinstance(node.items[1], SList):
    raise BDDLError(source, f"expected ({node.head()} (<{what}> ...)) with one list of rows",
                    node.line, node.col)
  rows = tuple(_number_row(r, n, source, what) for r in node.items[1].items)
  if not rows:
    raise BDDLError(source, f"expected at least one {what} in {node.head()}", node.line, node.col)
  return rows


def _region(node: Node, source: str) -> Region:
  if not isinstance(node, SList) or not node.items or not isinstance(node.items[0], Atom):
    raise BDDLError(source, "expected a region '(<name> (:target <entity>) ...)'", node.line,
                    node.col)
  name = node.items[0].text
  fields: dict[str, SList] = {}
  for item in node.items[1:]:
    key = item.head() if isinstance(item, SList) else None
    if key not in (":target", ":ranges", ":yaw_rotation", ":rgba"):
      raise BDDLError(source, f"region {name!r}: expected (:target ...), (:ranges ...), "
                      f"(:yaw_rotation ...) or (:rgba ...), found {item}", item.line, item.col)
    if key in fields:
      raise BDDLError(source, f"region {name!r}: duplicate {key}", item.line, item.col)
    fields[key] = item
  if ":target" not in fields:
    raise BDDLError(source, f"region {name!r}: expected a (:target <entity>) field", node.line,
                    node.col)
  t = fields[":target"]
  if len(t.items) != 2:
    raise BDDLError(source, f"region {name!r}: expected (:target <entity>)", t.line, t.col)
  target = _atom(t.items[1], source, "a target entity name")
  ranges = ()
  if ":ranges" in fields:
    ranges = _rows(fields[":ranges"], 4, source, "range (x_min y_min x_max y_max)")
    for r, row in zip(fields[":ranges"].items[1].items, ranges):
      if row[0] > row[2] or row[1] > row[3]:
        raise BDDLError(source, f"region {name!r}: range {row} has min > max (expected "
                        "x_min y_min x_max y_max)", r.line, r.col)
  yaw = ()
  if ":yaw_rotation" in fields:
    yaw = _rows(fields[":yaw_rotation"], 2, source, "yaw interval (lo hi)")
  rgba = None
  if ":rgba" in fields:
    node_rgba = fields[":rgba"]
    if len(node_rgba.items) != 2:
      raise BDDLError(source, f"region {name!r}: expected (:rgba (r g b a))", node_rgba.line,
                      node_rgba.col)
    rgba = _number_row(node_rgba.items[1], 4, source, "colour (r g b a)")
  return Region(name, target, ranges, yaw, rgba)  # pytype: disable=wrong-arg-types


def _typed_names(node: SList, source: str) -> tuple[Entity, ...]:
  """Parses `name1 name2 - type name3 - type2 ...` (the items after the section keyword)."""
  out, pending = [], []
  items = node.items[1:]
  i = 0
  while i < len(items):
    text = _atom(items[i], source, "a name, '-' or a type")
    if text == "-":
      if not pending:
        raise BDDLError(source, "expected at least one name before '-'", items[i].line,
                        items[i].col)
      if i + 1 >= len(items):
        raise BDDLError(source, f"expected a type after '-' for {pending}", items[i].line,
                        items[i].col)
      typ = _atom(items[i + 1], source, "a type name")
      out.extend(Entity(p, typ) for p in pending)
      pending = []
      i += 2
    else:
      pending.append(text)
      i += 1
  if pending:
    last = items[-1]
    raise BDDLError(source, f"expected '- <type>' after {pending} in {node.head()}", last.line,
                    last.col)
  return tuple(out)


def _predicate(node: Node, source: str) -> Predicate:
  if not isinstance(node, SList) or not node.items:
    raise BDDLError(source, f"expected a predicate '(<Name> <arg> ...)', found {node}", node.line,
                    node.col)
  raw = _atom(node.items[0], source, "a predicate name")
  canon = _CANONICAL.get(raw.lower())
  if canon is None:
    raise BDDLError(source, f"unknown predicate {raw!r}; expected one of "
                    f"{sorted(PREDICATE_ARITY)}", node.line, node.col)
  args = tuple(_atom(a, source, f"an argument of {canon}") for a in node.items[1:])
  if len(args) != PREDICATE_ARITY[canon]:
    raise BDDLError(source, f"{canon} expects {PREDICATE_ARITY[canon]} argument(s), got "
                    f"{len(args)}: {args}", node.line, node.col)
  return Predicate(canon, args, node.line, node.col)


def _goal(node: SList, source: str) -> tuple[Predicate, ...]:
  if len(node.items) != 2 or not isinstance(node.items[1], SList):
    raise BDDLError(source, "expected (:goal (And <predicate> ...))", node.line, node.col)
  body = node.items[1]
  head = body.head()
  if head is not None and head.lower() == "and":
    preds = tuple(_predicate(p, source) for p in body.items[1:])
    if not preds:
      raise BDDLError(source, "expected at least one predicate inside (And ...)", body.line,
                      body.col)
    return preds
  return (_predicate(body, source),)


def _check_references(spec: ProblemSpec, positions: dict[str, tuple[int, int]]) -> ProblemSpec:
  """Every predicate argument must name a declared entity or region; returns `spec` with the
  regions whose target is undeclared moved to `unbound_regions` (module docstring)."""
  src = spec.source
  entities = [e.name for e in spec.fixtures + spec.objects]
  dup = sorted({n for n in entities if entities.count(n) > 1})
  if dup:
    raise BDDLError(src, f"names declared more than once in :fixtures/:objects: {dup}")
  regions = [r.full_name for r in spec.regions]
  dup = sorted({n for n in regions if regions.count(n) > 1})
  if dup:
    raise BDDLError(src, f"regions declared more than once: {dup}")
  known_entities = set(entities)
  bound = tuple(r for r in spec.regions if r.target in known_entities)
  unbound = tuple(r for r in spec.regions if r.target not in known_entities)

  def hint() -> str:
    # Why a name the author meant may be missing: its region targets an undeclared entity.
    notes = []
    for r in unbound:
      line, _ = positions.get("region:" + r.full_name, (None, None))
      notes.append(f"region {r.name!r} (line {line}) targets {r.target!r}, which is not a "
                   f"declared fixture or object (declared: {sorted(known_entities)})")
    return ("; note: " + "; ".join(notes)) if notes else ""

  known = known_entities | {r.full_name for r in bound}
  for section, preds in (("init", spec.init), ("goal", spec.goal)):
    for p in preds:
      missing = [a for a in p.args if a not in known]
      if missing:
        raise BDDLError(src, f"(:{section}) {p.name} refers to undeclared name(s) {missing}; "
                        "expected a fixture, an object or a region '<target>_<region>'" + hint(),
                        p.line, p.col)
  for name in spec.obj_of_interest:
    if name not in known:
      raise BDDLError(src, f"(:obj_of_interest) lists {name!r}, which is not a declared fixture, "
                      "object or region" + hint())
  return dataclasses.replace(spec, regions=bound, unbound_regions=unbound)


def parse_bddl(text: str, source: str = "<string>") -> ProblemSpec:
  """Parses BDDL text into a `ProblemSpec`.

  Args:
    text: the file contents.
    source: a name for error messages.

  Returns:
    The validated problem.

  Raises:
    BDDLError: naming the source, line and column and what was expected, for syntax errors,
      unknown sections or predicates, wrong arities and references to undeclared names.
  """
  top = read(text, source)
  if top.head() != "define":
    raise BDDLError(source, f"expected '(define (problem <name>) ...)', found {top.head()!r}",
                    top.line, top.col)
  if len(top.items) < 2 or not isinstance(top.items[1], SList) or top.items[1].head() != "problem" \
      or len(top.items[1].items) != 2:
    node = top.items[1] if len(top.items) > 1 else top
    raise BDDLError(source, "expected '(problem <name>)' right after 'define'", node.line,
                    node.col)
  problem = _atom(top.items[1].items[1], source, "a problem name")
  sections: dict[str, SList] = {}
  for item in top.items[2:]:
    key = item.head() if isinstance(item, SList) else None
    if key not in _SECTIONS:
      raise BDDLError(source, f"expected a section {list(_SECTIONS)}, found {item}", item.line,
                      item.col)
    if key in sections:
      raise BDDLError(source, f"duplicate section {key}", item.line, item.col)
    sections[key] = item
  missing = [k for k in _REQUIRED if k not in sections]
  if missing:
    raise BDDLError(source, f"missing required section(s) {missing}", top.line, top.col)

  dom = sections[":domain"]
  if len(dom.items) != 2:
    raise BDDLError(source, "expected (:domain <name>)", dom.line, dom.col)
  domain = _atom(dom.items[1], source, "a domain name")
  lang = sections[":language"]
  words = [_atom(w, source, "a word of the instruction") for w in lang.items[1:]]
  if not words:
    raise BDDLError(source, "expected a non-empty (:language ...)", lang.line, lang.col)

  regions, positions = [], {}
  if ":regions" in sections:
    for node in sections[":regions"].items[1:]:
      regions.append(_region(node, source))
      positions["region:" + regions[-1].full_name] = (node.line, node.col)
  fixtures = _typed_names(sections[":fixtures"], source) if ":fixtures" in sections else ()
  objects = _typed_names(sections[":objects"], source)
  ooi = ()
  if ":obj_of_interest" in sections:
    ooi = tuple(_atom(a, source, "an object or region name")
                for a in sections[":obj_of_interest"].items[1:])
  init = tuple(_predicate(p, source) for p in sections[":init"].items[1:])
  goal = _goal(sections[":goal"], source)
  spec = ProblemSpec(problem, domain, " ".join(words), tuple(regions), fixtures, objects, ooi,
                     init, goal, source)
  return _check_references(spec, positions)


def parse_bddl_file(path: str | os.PathLike) -> ProblemSpec:
  """Reads and parses one `.bddl` file; errors name the path."""
  path = os.fspath(path)
  try:
    with open(path, encoding="utf-8") as f:
      text = f.read()
  except OSError as e:
    raise BDDLError(path, f"cannot read the BDDL file: {e.strerror}") from e
  return parse_bddl(text, path)
