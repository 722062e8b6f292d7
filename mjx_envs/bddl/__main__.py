"""Checks BDDL files against what `mjx_envs` can build: `python -m mjx_envs.bddl check FILE...`.

  python -m mjx_envs.bddl check path/to/LIBERO/libero/libero/bddl_files/libero_goal/*.bddl

For every file it prints one row: whether it parsed, whether its scene built (compiled with C
MuJoCo), and every name without a stand-in (problem class, object / fixture types, sites); below
the table, the parse or build error of each failing file and the regions LIBERO's file leaves
unbound (targets declared nowhere, which the parser ignores). Exit status 0 when every file
built, 1 otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

from mjx_envs.bddl.problem import parse_bddl_file
from mjx_envs.bddl.sexpr import BDDLError


@dataclasses.dataclass(frozen=True)
class CheckResult:
  """The outcome of checking one file.

  Attributes:
    path: the file.
    parsed: it parsed (`parse_bddl_file` raised nothing).
    built: its scene compiled.
    missing: names without a stand-in (`mjx_envs.tasks.scene.MissingNames.names()`).
    unbound_regions: full names of regions whose target is declared nowhere.
    error: the parse or build error message, or "".
  """

  path: str
  parsed: bool
  built: bool
  missing: tuple[str, ...] = ()
  unbound_regions: tuple[str, ...] = ()
  error: str = ""


def check_file(path: str) -> CheckResult:
  """Parses one BDDL file and builds its scene; never raises for a bad file.

  Args:
    path: a `.bddl` file in LIBERO's syntax.

  Returns:
    A `CheckResult`.
  """
  # Imported here: the parser package sits below `mjx_envs.tasks`, which imports it.
  from mjx_envs.tasks import scene as scene_lib  # pylint: disable=import-outside-toplevel

  try:
    problem = parse_bddl_file(path)
  except BDDLError as e:
    return CheckResult(path, False, False, error=str(e))
  unbound = tuple(r.full_name for r in problem.unbound_regions)
  missing = scene_lib.find_missing(problem)
  if missing:
    return CheckResult(path, True, False, tuple(missing.names()), unbound,
                       f"{path}: {missing.describe()}")
  try:
    scene_lib.build_scene(problem)
  except Exception as e:  # pylint: disable=broad-except
    # Anything else (a compile error, a bad category) is a build failure to report, not a crash.
    return CheckResult(path, True, False, (), unbound, f"{path}: {type(e).__name__}: {e}")
  return CheckResult(path, True, True, (), unbound)


def format_table(results: list[CheckResult]) -> str:
  """The report: one row per file, then error and unbound-region notes."""
  yes = lambda b: "yes" if b else "no"
  names = [os.path.basename(r.path) for r in results]
  width = max([len("FILE")] + [len(n) for n in names])
  lines = [f"{'FILE':<{width}}  PARSED  BUILT  MISSING"]
  for name, r in zip(names, results):
    missing = ", ".join(r.missing) if r.missing else "-"
    lines.append(f"{name:<{width}}  {yes(r.parsed):<6}  {yes(r.built):<5}  {missing}")
  notes = [r.error for r in results if r.error]
  notes += [f"{r.path}: unbound region(s) ignored: {', '.join(r.unbound_regions)}"
            for r in results if r.unbound_regions]
  built = sum(r.built for r in results)
  lines.append(f"{built}/{len(results)} built")
  return "\n".join(lines + notes)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m mjx_envs.bddl",
                                   description=__doc__.split("\n")[0])
  sub = parser.add_subparsers(dest="command", required=True)
  check = sub.add_parser("check", help="parse and build BDDL files, list missing names")
  check.add_argument("files", nargs="+", help="BDDL files")
  args = parser.parse_args(argv)
  results = [check_file(p) for p in args.files]
  print(format_table(results))
  return 0 if all(r.built for r in results) else 1


if __name__ == "__main__":
  sys.exit(main())
