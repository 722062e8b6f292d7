"""Multi-controller start-up: ``jax.distributed.initialize`` from SLURM, Kubernetes or explicit env.

d4m-jax runs one Python process per host (or per GPU); every process calls ``initialize()``
before it touches a device, after which ``jax.devices()`` lists the devices of all processes and
one jitted program spans them. Where the process layout comes from, in order:

1. explicit arguments to ``initialize`` (all of coordinator, count and id);
2. ``D4M_COORDINATOR_ADDRESS`` / ``D4M_NUM_PROCESSES`` / ``D4M_PROCESS_ID`` (``launch/local.sh``),
   or JAX's own ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID``; on a
   Kubernetes indexed Job / JobSet the id may come from ``JOB_COMPLETION_INDEX`` instead
   (``launch/k8s_jobset.yaml`` sets the coordinator to pod 0 of the headless service);
3. a SLURM step (``srun``): ``SLURM_NTASKS`` processes, id ``SLURM_PROCID``; the coordinator
   (first node of the step, a port derived from the job id) and the per-task GPU
   (``SLURM_LOCALID``) are left to JAX's SLURM detection;
4. an Open MPI ``mpirun`` (``OMPI_COMM_WORLD_SIZE`` / ``_RANK``), coordinator again from JAX.

One process (nothing found, or a count of 1) is a no-op. ``D4M_DISTRIBUTED=0`` turns detection
off; ``D4M_DISTRIBUTED=1`` (the sbatch / Kubernetes templates) makes a missing layout an error
instead of a silent single-process run. On the CPU backend cross-process collectives go over
gloo, the default of ``jax_cpu_collectives_implementation`` in jax 0.10.2 (jaxlib ships it), so
``launch/local.sh`` runs need no extra flag (``tests/test_multiprocess.py``).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Mapping, Sequence

import jax

_EXPLICIT_VARS = (
  ("D4M_COORDINATOR_ADDRESS", "D4M_NUM_PROCESSES", "D4M_PROCESS_ID"),
  ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"),
)
_K8S_INDEX = "JOB_COMPLETION_INDEX"  # set by Kubernetes on every pod of an indexed Job


@dataclasses.dataclass(frozen=True)
class ProcessLayout:
  """Where this process sits in a multi-controller run.

  Attributes:
    source: "single", "explicit", "env", "kubernetes", "slurm" or "mpi".
    num_processes: processes in the run (1 for "single").
    process_id: this process's rank in [0, num_processes).
    coordinator_address: "host:port" of process 0's coordinator service; None for "single", and
      for "slurm" / "mpi" where JAX derives it (the step's node list, Open MPI's HNP URI).
    local_device_ids: devices this process owns, or None for JAX's default (all local devices;
      one GPU per task under SLURM).
  """

  source: str
  num_processes: int = 1
  process_id: int = 0
  coordinator_address: str | None = None
  local_device_ids: tuple[int, ...] | None = None

  @property
  def is_multiprocess(self) -> bool:
    return self.num_processes > 1


_SINGLE = ProcessLayout(source="single")
_initialized: ProcessLayout | None = None


def _int(env: Mapping[str, str], name: str) -> int:
  value = env[name]
  try:
    return int(value)
  except ValueError:
    raise ValueError(f"environment variable {name}={value!r} is not an integer") from None


def _checked(layout: ProcessLayout) -> ProcessLayout:
  if layout.num_processes < 1:
    raise ValueError(f"{layout.source} layout: num_processes must be >= 1, got {layout}")
  if not 0 <= layout.process_id < layout.num_processes:
    raise ValueError(
      f"{layout.source} layout: process_id {layout.process_id} outside [0, "
      f"{layout.num_processes})"
    )
  if layout.coordinator_address is not None and ":" not in layout.coordinator_address:
    raise ValueError(
      f"{layout.source} layout: coordinator address {layout.coordinator_address!r} needs a port "
      "(host:port)"
    )
  return layout if layout.num_processes > 1 else _SINGLE


def resolve(
  env: Mapping[str, str] | None = None,
  *,
  coordinator_address: str | None = None,
  num_processes: int | None = None,
  process_id: int | None = None,
  local_device_ids: Sequence[int] | None = None,
) -> ProcessLayout:
  """Works out the process layout without initialising anything (pure; see module docstring).

  Args:
    env: environment to read (default ``os.environ``).
    coordinator_address: explicit "host:port" of process 0.
    num_processes: explicit process count.
    process_id: explicit rank of this process.
    local_device_ids: devices this process should own (explicit or "env" layouts only).

  Returns:
    The layout; ``source == "single"`` when there is nothing to initialise.

  Raises:
    ValueError: explicit arguments given only in part, a partial set of environment variables,
      a non-integer count / id, an id out of range, or ``D4M_DISTRIBUTED=1`` with no layout.
  """
  env = os.environ if env is None else env
  ids = None if local_device_ids is None else tuple(int(i) for i in local_device_ids)
  explicit = (coordinator_address, num_processes, process_id)
  if any(v is not None for v in explicit):
    if any(v is None for v in explicit):
      raise ValueError(
        "distributed.initialize: pass all of coordinator_address, num_processes and process_id "
        f"or none; got {explicit}"
      )
    return _checked(ProcessLayout("explicit", num_processes, process_id, coordinator_address, ids))
  mode = env.get("D4M_DISTRIBUTED", "")
  if mode not in ("", "0", "1"):
    raise ValueError(f"D4M_DISTRIBUTED must be unset, 0 or 1, got {mode!r}")
  if mode == "0":
    return _SINGLE
  for addr_var, count_var, id_var in _EXPLICIT_VARS:
    present = [v for v in (addr_var, count_var, id_var) if v in env]
    if not present or present == ["JAX_COORDINATOR_ADDRESS"]:
      # JAX reads a lone JAX_COORDINATOR_ADDRESS itself (e.g. next to SLURM's count and id).
      continue
    if id_var not in env and _K8S_INDEX in env and addr_var in env and count_var in env:
      layout = ProcessLayout(
        "kubernetes", _int(env, count_var), _int(env, _K8S_INDEX), env[addr_var], ids
      )
      return _checked(layout)
    missing = [v for v in (addr_var, count_var, id_var) if v not in env]
    if missing:
      raise ValueError(f"distributed env: {present} set but {missing} missing")
    layout = ProcessLayout("env", _int(env, count_var), _int(env, id_var), env[addr_var], ids)
    return _checked(layout)
  # Inside an srun step (SLURM_STEP_NODELIST is what JAX's SLURM detection reads; a bare batch
  # script without srun has no step node list, so a plain `python` there stays single-process).
  if "SLURM_STEP_NODELIST" in env and "SLURM_NTASKS" in env and "SLURM_PROCID" in env:
    return _checked(ProcessLayout("slurm", _int(env, "SLURM_NTASKS"), _int(env, "SLURM_PROCID")))
  if "OMPI_COMM_WORLD_SIZE" in env and "OMPI_MCA_orte_hnp_uri" in env:  # mpirun; JAX finds the rest
    return _checked(
      ProcessLayout("mpi", _int(env, "OMPI_COMM_WORLD_SIZE"), _int(env, "OMPI_COMM_WORLD_RANK"))
    )
  if mode == "1":
    raise ValueError(
      "D4M_DISTRIBUTED=1 but no process layout found: set D4M_COORDINATOR_ADDRESS, "
      "D4M_NUM_PROCESSES and D4M_PROCESS_ID (or JOB_COMPLETION_INDEX), or launch with srun"
    )
  return _SINGLE


def initialize(
  *,
  coordinator_address: str | None = None,
  num_processes: int | None = None,
  process_id: int | None = None,
  local_device_ids: Sequence[int] | None = None,
  env: Mapping[str, str] | None = None,
  timeout_s: int = 300,
) -> ProcessLayout:
  """Joins the multi-controller run this process belongs to; idempotent, a no-op alone.

  Must run before anything initialises a JAX backend (``jax.devices()``, any computation).
  Arguments as in ``resolve``.

  Args:
    coordinator_address: explicit "host:port" of process 0.
    num_processes: explicit process count.
    process_id: explicit rank of this process.
    local_device_ids: devices this process owns.
    env: environment to read (default ``os.environ``).
    timeout_s: how long to wait for every process to reach the coordinator.

  Returns:
    The layout joined (the first call's layout on repeated calls).

  Raises:
    ValueError: see ``resolve``.
    RuntimeError: called again with a different explicit layout.
  """
  global _initialized
  if _initialized is not None:
    again = (coordinator_address, num_processes, process_id)
    if any(v is not None for v in again):
      wanted = resolve(
        env, coordinator_address=coordinator_address, num_processes=num_processes,
        process_id=process_id, local_device_ids=local_device_ids,
      )
      if (wanted.num_processes, wanted.process_id) != (
        _initialized.num_processes, _initialized.process_id
      ):
        raise RuntimeError(f"distributed already initialised as {_initialized}, asked for {wanted}")
    return _initialized
  layout = resolve(
    env, coordinator_address=coordinator_address, num_processes=num_processes,
    process_id=process_id, local_device_ids=local_device_ids,
  )
  if not layout.is_multiprocess:
    _initialized = layout
    return layout
  if jax.distributed.is_initialized():  # someone called jax.distributed.initialize directly
    _initialized = layout
    return layout
  jax.distributed.initialize(
    coordinator_address=layout.coordinator_address,
    num_processes=layout.num_processes,
    process_id=layout.process_id,
    local_device_ids=None if layout.local_device_ids is None else list(layout.local_device_ids),
    initialization_timeout=timeout_s,
  )
  _initialized = layout
  return layout


def is_primary() -> bool:
  """Whether this is process 0 (the one that prints and writes shared files)."""
  return jax.process_index() == 0


def barrier(name: str, timeout_s: int = 600) -> None:
  """Blocks until every process reaches ``barrier(name)``; a no-op for one process.

  Uses the coordination service (no device collective), so it may wait longer than the 30 s
  a gloo (CPU) collective waits for its peers: call it after an ahead-of-time compile when
  processes may finish compiling far apart (one loads from the persistent cache, the other
  compiles). Each name may be used once per run.

  Args:
    name: unique barrier key.
    timeout_s: how long to wait before raising.
  """
  from orbax.checkpoint import multihost  # the client-backed barrier; orbax is a dependency

  multihost.get_barrier_sync_fn()(key=f"d4m:{name}", timeout_ms=int(timeout_s * 1000))
