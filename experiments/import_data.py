"""Converts real-world demonstration data into the collect layout (``docs/dataset_format.md``).

  python -m experiments.import_data --format libero_hdf5 SRC OUT [--suite NAME]
      [--image_convention opengl]      # for OpenVLA's attribute-less regenerated files
  python -m experiments.import_data --format lerobot SRC OUT [--suite NAME]
      [--camera_map observation.images.image=agentview_rgb,...] [--flip horizontal]

SRC is a LIBERO ``*_demo.hdf5`` file or a directory of them (``libero_hdf5``), or a LeRobot v2
dataset root (``lerobot``). Output files ``OUT/<suite>/<task>_demo.hdf5`` are written atomically
and read by ``d4m_jax.data.episodes.open_episodes``; ``OUT/import_summary.json`` lists them.
"""

from __future__ import annotations

import json
import os

from absl import app, flags

from d4m_jax import video_files
from d4m_jax.data import lerobot_import, libero_import

def parse_camera_map(text: str) -> dict[str, str]:
  """``"a=b,c=d"`` -> ``{"a": "b", "c": "d"}``.

  Raises:
    ValueError: an entry without ``=``.
  """
  out = {}
  for item in filter(None, (s.strip() for s in text.split(","))):
    if "=" not in item:
      raise ValueError(f"--camera_map entry {item!r} is not KEY=CAMERA")
    key, camera = item.split("=", 1)
    out[key.strip()] = camera.strip()
  return out


def run(fmt: str, src: str, out: str, *, suite: str | None = None, image_convention=None,
        camera_map: dict[str, str] | None = None, flip: str = "none", compression: str = "gzip",
        progress: bool = True) -> dict:
  """Imports ``src`` into ``out``; returns (and writes ``out/import_summary.json``) the summary."""
  import tqdm  # pylint: disable=import-outside-toplevel

  with tqdm.tqdm(desc=f"import {fmt}", unit="episode", disable=not progress) as bar:
    if fmt == "libero_hdf5":
      bar.total = libero_import.count_episodes(src, image_convention)
      summary = libero_import.import_libero_hdf5(
        src, out, suite=suite, image_convention=image_convention, compression=compression,
        on_episode=bar.update)
    elif fmt == "lerobot":
      bar.total = len(lerobot_import.read_meta(src)[1])
      summary = lerobot_import.import_lerobot(
        src, out, suite=suite or "lerobot", camera_map=camera_map, flip=flip,
        compression=compression, on_episode=bar.update)
    else:
      raise ValueError(f"unknown format {fmt!r}; expected libero_hdf5 or lerobot")
  os.makedirs(out, exist_ok=True)
  video_files.write_json(os.path.join(out, "import_summary.json"), summary)
  return summary


def define_flags() -> None:
  """Registers the CLI flags (only when run as a program, so importing this module claims no
  flag names)."""
  flags.DEFINE_enum("format", None, ["libero_hdf5", "lerobot"], "Source format.")
  flags.DEFINE_string("suite", None, "Output sub-folder (default: source folder / lerobot).")
  flags.DEFINE_enum("image_convention", None, ["opencv", "opengl"],
                    "libero_hdf5: orientation of files lacking the attribute.")
  flags.DEFINE_string("camera_map", "", "lerobot: key=camera pairs, comma-separated.")
  flags.DEFINE_enum("flip", "none", ["none", "horizontal", "vertical", "rotate180"],
                    "lerobot: flip applied to every frame.")
  flags.DEFINE_enum("compression", "gzip", ["gzip", "none"], "Image compression.")


def main(argv):
  f = flags.FLAGS
  if len(argv) != 3 or f.format is None:
    raise app.UsageError("usage: python -m experiments.import_data --format {libero_hdf5,lerobot} "
                         "SRC OUT")
  summary = run(f.format, argv[1], argv[2], suite=f.suite, image_convention=f.image_convention,
                camera_map=parse_camera_map(f.camera_map), flip=f.flip,
                compression=f.compression)
  print(json.dumps({k: summary[k] for k in ("format", "episodes", "steps")}
                   | {"files": [x["path"] for x in summary["files"]]}, indent=1), flush=True)


if __name__ == "__main__":
  define_flags()
  app.run(main)
