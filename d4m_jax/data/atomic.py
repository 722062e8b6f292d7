"""Atomic file writes: build the file in a hidden temporary sibling, then ``os.replace`` it.

A reader (or a crash) sees the old file or the complete new one, never a partial write; the
temporary is named ``.<name>.<random><suffix>`` so directory listings of ``*.npz`` /
``*_demo.hdf5`` never pick it up.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from typing import Iterator


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp") -> Iterator[str]:
  """Yields a temporary path next to ``path``; on success it is fsynced and renamed to ``path``.

  On an exception the temporary is removed and ``path`` is left untouched. The parent directory
  is created if needed.
  """
  path = os.fspath(path)
  directory = os.path.dirname(os.path.abspath(path))
  os.makedirs(directory, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{os.path.basename(path)}.", suffix=suffix)
  os.close(fd)
  # mkstemp makes the file 0600; give the result the permissions a plain open() would.
  umask = os.umask(0o022)
  os.umask(umask)
  os.chmod(tmp, 0o666 & ~umask)
  try:
    yield tmp
    with open(tmp, "rb+") as f:
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise
