"""BDDL (LIBERO `bddl_files` syntax) parsing: `parse_bddl_file(path) -> ProblemSpec`."""

from mjx_envs.bddl.problem import (
  PREDICATE_ARITY,
  Entity,
  Predicate,
  ProblemSpec,
  Region,
  language_from_filename,
  parse_bddl,
  parse_bddl_file,
)
from mjx_envs.bddl.sexpr import BDDLError

__all__ = [
  "BDDLError",
  "Entity",
  "PREDICATE_ARITY",
  "Predicate",
  "ProblemSpec",
  "Region",
  "language_from_filename",
  "parse_bddl",
  "parse_bddl_file",
]
