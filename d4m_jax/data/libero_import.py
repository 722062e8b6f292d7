"""Imports LIBERO's original HDF5 demos (``libero.md`` section 7.1) into the collect layout.

LIBERO files already use the layout (``/data/demo_i/{actions, states, robot_states, obs/...}``);
what changes is the image orientation (LIBERO stores frames bottom row first,
``macros_image_convention = "opengl"``; the output is upright) and the attributes: LIBERO's
``env_name``, ``problem_info``, ``env_args``, ``bddl_file_name`` and ``bddl_file_content`` are
kept, and ``language``, ``task_name``, ``suite`` and the source are added. OpenVLA's regenerated
"no-noops" files have the same arrays without attributes: pass ``image_convention`` for them (the
language is then rebuilt from the file name, as OpenVLA does).

Output: ``<out>/<suite>/<task>_demo.hdf5``, ``suite`` defaulting to the source file's folder name
(LIBERO's ``<suite>/<task>_demo.hdf5``). Each file is read one demo at a time and written
atomically.
"""

from __future__ import annotations

import os
from typing import Any, Callable

from d4m_jax.data import episode_writer
from d4m_jax.data import episodes as episodes_lib

# LIBERO /data attributes carried over unchanged.
_KEPT_ATTRS = ("env_name", "problem_info", "env_args", "bddl_file_name", "bddl_file_content")


def import_libero_hdf5(
  src: str | os.PathLike,
  out_dir: str | os.PathLike,
  *,
  suite: str | None = None,
  image_convention: str | None = None,
  compression: str = "gzip",
  on_episode: Callable[[], Any] | None = None,
) -> dict:
  """Converts one LIBERO ``*_demo.hdf5`` file or a directory of them.

  Args:
    src: a file or a directory searched recursively for ``*_demo.hdf5``.
    out_dir: output root.
    suite: output sub-folder; None uses each file's parent folder name.
    image_convention: for files without ``macros_image_convention`` ("opengl" for LIBERO's
      renders); None requires the attribute.
    compression: image compression of the output (``"gzip"`` or ``"none"``).
    on_episode: called after each episode is written (progress bars).

  Returns:
    Summary ``{"format", "source", "out", "episodes", "steps", "files": [{...}]}``.

  Raises:
    FileNotFoundError: no input files.
    ValueError: a corrupt or inconsistent input file (names file, key and shape).
  """
  files = episodes_lib.find_demo_files(src)
  # Index (and so validate) every input before writing anything.
  datasets = [episodes_lib.EpisodeDataset([f], image_convention=image_convention) for f in files]
  summary = {"format": "libero_hdf5", "source": os.fspath(src), "out": os.fspath(out_dir),
             "episodes": 0, "steps": 0, "files": []}
  for path, ds in zip(files, datasets):
    with ds:
      attrs = ds.file_attrs[path]
      info = ds.infos[0]
      file_suite = suite or os.path.basename(os.path.dirname(os.path.abspath(path))) or "libero"
      file_attrs = {k: attrs[k] for k in _KEPT_ATTRS if k in attrs}
      file_attrs.update(language=info.language, task_name=info.task, suite=file_suite,
                        source_format="libero_hdf5", source_file=os.path.abspath(path))
      if "bddl_language" not in attrs:
        file_attrs["bddl_language"] = info.language

      def stream(ds=ds):
        for i in range(len(ds)):
          yield ds[i]
          if on_episode is not None:
            on_episode()

      dest = os.path.join(os.fspath(out_dir), file_suite, f"{info.task}_demo.hdf5")
      episode_writer.write_episode_file(dest, stream(), file_attrs, compression=compression)
      steps = sum(i.num_steps for i in ds.infos)
      summary["files"].append({"path": dest, "source": path, "task": info.task,
                               "language": info.language, "episodes": len(ds), "steps": steps})
      summary["episodes"] += len(ds)
      summary["steps"] += steps
  return summary


def count_episodes(src: str | os.PathLike, image_convention: str | None = None) -> int:
  """Demos in the LIBERO files at ``src`` (for a progress bar's total)."""
  with episodes_lib.open_episodes(src, image_convention=image_convention) as ds:
    return len(ds)
