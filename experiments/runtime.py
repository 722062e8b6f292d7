"""Process set-up shared by the experiment entry points."""

import datetime
import os

import jax
from absl import logging

from d4m_jax import distributed, video_files


def setup() -> distributed.ProcessLayout:
  """Multi-controller init (SLURM / Kubernetes / launch/local.sh env), RNG and logging defaults.

  Returns:
    The process layout joined (``source == "single"`` for a one-process run).
  """
  # Before anything touches a device; a no-op for one process (d4m_jax/distributed.py).
  layout = distributed.initialize()
  # Random bits that shard like the arrays they fill: no all-gathers for noise under FSDP/CP.
  jax.config.update("jax_threefry_partitionable", True)
  # orbax logs every file operation at INFO; progress lines go to stdout instead.
  logging.set_verbosity(logging.WARNING)
  return layout


def run_workdir(flag_value: str | None, name: str) -> str:
  """The run directory: ``--workdir`` if given, else a fresh ``runs/<name>/<timestamp>``.

  Printed (absolute) so a run's output can be found from its log.
  """
  workdir = flag_value or os.path.join(
    "runs", name, datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
  print(f"workdir {os.path.abspath(workdir)}", flush=True)
  return workdir


def write_report(report: dict, path: str, json_path: str = "") -> None:
  """Writes a run's JSON report into its run directory (`path`) and, with `--json`, also to
  `json_path`; both atomically (a crashed write never leaves half a file)."""
  video_files.write_json(path, report)
  if json_path:
    video_files.write_json(json_path, report)
