"""Process set-up shared by the experiment entry points."""

import os

import jax
from absl import logging


def setup() -> None:
  """Multi-host init (when launched with D4M_DISTRIBUTED=1), RNG and logging defaults."""
  if os.environ.get("D4M_DISTRIBUTED") == "1":
    # Reads the coordinator / process ids from SLURM, Open MPI or the JAX_* variables.
    jax.distributed.initialize()
  # Random bits that shard like the arrays they fill: no all-gathers for noise under FSDP/CP.
  jax.config.update("jax_threefry_partitionable", True)
  # orbax logs every file operation at INFO; progress lines go to stdout instead.
  logging.set_verbosity(logging.WARNING)
