"""S-expression reader for BDDL files, keeping line and column numbers.

BDDL (the format of LIBERO's `bddl_files`) is a small Lisp-like syntax: parenthesised lists of
whitespace-separated atoms, with `;` starting a comment that runs to the end of the line. This
module turns text into a tree of `Atom` and `SList` nodes that remember where they started, so
that the problem parser (`mjx_envs.bddl.problem`) can report errors as `file:line:col: ...`.
"""

from __future__ import annotations

import dataclasses
from typing import Union


class BDDLError(ValueError):
  """A malformed or inconsistent BDDL file.

  The message always starts with `<source>:<line>:<col>:` (or `<source>:` when no position
  applies) and says what was expected.
  """

  def __init__(self, source: str, message: str, line: int | None = None, col: int | None = None):
    self.source = source
    self.line = line
    self.col = col
    self.detail = message
    where = source if line is None else f"{source}:{line}:{col}"
    super().__init__(f"{where}: {message}")


@dataclasses.dataclass(frozen=True)
class Atom:
  """A bare token: a keyword (`:objects`), a name (`plate_1`), a number (`0.05`) or `-`."""

  text: str
  line: int
  col: int

  def __str__(self) -> str:
    return self.text


@dataclasses.dataclass(frozen=True)
class SList:
  """A parenthesised list; `line`/`col` point at its opening parenthesis."""

  items: tuple[Node, ...]
  line: int
  col: int

  def head(self) -> str | None:
    """The first item's text when it is an atom (e.g. `:regions`), else None."""
    if self.items and isinstance(self.items[0], Atom):
      return self.items[0].text
    return None

  def __str__(self) -> str:
    return "(" + " ".join(str(i) for i in self.items) + ")"


Node = Union[Atom, SList]


def _tokens(text: str, source: str):
  """Yields (kind, text, line, col) with kind in {'(', ')', 'atom'}; lines and columns from 1."""
  line, col, i, n = 1, 1, 0, len(text)
  while i < n:
    c = text[i]
    if c == "\n":
      line, col, i = line + 1, 1, i + 1
    elif c.isspace():
      col, i = col + 1, i + 1
    elif c == ";":
      while i < n and text[i] != "\n":
        i += 1
    elif c in "()":
      yield c, c, line, col
      col, i = col + 1, i + 1
    else:
      start, start_col = i, col
      while i < n and not text[i].isspace() and text[i] not in "();":
        i += 1
      col += i - start
      yield "atom", text[start:i], line, start_col
  yield "eof", "", line, col


def read(text: str, source: str = "<string>") -> SList:
  """Reads exactly one top-level list from `text`.

  Args:
    text: the file contents.
    source: a name for error messages (usually the file path).

  Returns:
    The top-level `SList`.

  Raises:
    BDDLError: on an unbalanced parenthesis, a stray atom outside the top-level list, an empty
      file or trailing content after the top-level list.
  """
  stack: list[tuple[list[Node], int, int]] = []
  top: SList | None = None
  for kind, tok, line, col in _tokens(text, source):
    if kind == "eof":
      if stack:
        _, open_line, open_col = stack[-1]
        raise BDDLError(
          source, f"expected ')' to close this '(', but the file ended at line {line}, col {col}",
          open_line, open_col)
      if top is None:
        raise BDDLError(source, "expected a '(define ...)' form, but the file is empty", line, col)
      return top
    if kind == ")" and not stack:
      raise BDDLError(source, "unexpected ')' with no matching '('", line, col)
    if top is not None:
      raise BDDLError(source, f"expected end of file after the top-level form, found {tok!r}",
                      line, col)
    if kind == "(":
      stack.append(([], line, col))
    elif kind == ")":
      if not stack:
        raise BDDLError(source, "unexpected ')' with no matching '('", line, col)
      items, open_line, open_col = stack.pop()
      node = SList(tuple(items), open_line, open_col)
      if stack:
        stack[-1][0].append(node)
      else:
        top = node
    else:
      if not stack:
        raise BDDLError(source, f"expected '(' to start a form, found {tok!r}", line, col)
      stack[-1][0].append(Atom(tok, line, col))
  raise AssertionError("unreachable: the token stream always ends with eof")
