"""Logical axis names, the dimension-letter legend, and mesh helpers.

Models name the axes of every parameter and of the activations at block
boundaries with the logical names below; only the experiment config says how a
logical name maps onto mesh axes (``rules``). This keeps one model definition
usable for single-device CPU tests, FSDP, and FSDP + context parallelism.

Dimension letters used in shape comments and einsum strings across d4m_jax:

  B batch               T latent frames           H, W latent height / width
  S tokens (T*H*W)      D model width             N attention heads
  K head dim            F MLP width               L layers (scanned blocks)
  C channels            X text tokens             E text-embedding width
  A action dim          R AdaLN-LoRA rank

Mesh axes (see ``MeshConfig``): ``data`` (pure data parallel, parameters
replicated), ``fsdp`` (data parallel with parameters, gradients and optimizer
state sharded), ``context`` (the token sequence split over latent time), and
``tensor`` (heads / MLP split; size 1 unless asked for).
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import math
from typing import Any, Iterator, Mapping, Sequence

import jax
import numpy as np
from jax.experimental import mesh_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

# --- Logical axis names -----------------------------------------------------
# Parameters.
EMBED = "embed"  # D on weights: the FSDP axis.
MLP = "mlp"  # F on weights.
HEADS = "heads"  # N*K on attention projections.
KV = "kv"  # K on per-head norm weights.
CONTEXT_EMBED = "context_embed"  # E, the text embedding width, on k/v weights.
LORA = "lora"  # R, AdaLN-LoRA rank.
PATCH_IN = "patch_in"  # flattened patch features (72 / 68).
PATCH_OUT = "patch_out"  # flattened output patch features (64).
LAYERS = "layers"  # leading axis of scanned (stacked) block parameters.
# Activations.
BATCH = "batch"
TIME = "time"  # latent frames: the context-parallel axis.
HEIGHT = "height"
WIDTH = "width"
LENGTH = "length"  # flattened tokens S = T*H*W, T outermost.
ACT_EMBED = "act_embed"  # D on activations (replicated by default).
ACT_HEADS = "act_heads"  # N on activations.
ACT_MLP = "act_mlp"  # F on activations.
TEXT_LENGTH = "text_length"  # X.
CHANNELS = "channels"

DATA_AXIS = "data"
FSDP_AXIS = "fsdp"
CONTEXT_AXIS = "context"
TENSOR_AXIS = "tensor"
MESH_AXES = (DATA_AXIS, FSDP_AXIS, CONTEXT_AXIS, TENSOR_AXIS)

Rules = tuple[tuple[str, Any], ...]

# Default logical -> mesh rules for the DiT. Weights shard their D axis over
# fsdp *and* context (upstream FSDP shards over every data-parallel rank, CP
# ranks included), activations shard batch over (data, fsdp) and tokens over
# context. Heads / MLP go to tensor, which is size 1 unless configured.
DEFAULT_RULES: Rules = (
  (EMBED, (FSDP_AXIS, CONTEXT_AXIS)),
  (MLP, TENSOR_AXIS),
  (HEADS, TENSOR_AXIS),
  (KV, None),
  (CONTEXT_EMBED, (FSDP_AXIS, CONTEXT_AXIS)),
  (LORA, None),
  (PATCH_IN, None),
  (PATCH_OUT, None),
  (LAYERS, None),
  (BATCH, (DATA_AXIS, FSDP_AXIS)),
  (TIME, CONTEXT_AXIS),
  (LENGTH, CONTEXT_AXIS),
  (HEIGHT, None),
  (WIDTH, None),
  (ACT_EMBED, None),
  (ACT_HEADS, TENSOR_AXIS),
  (ACT_MLP, TENSOR_AXIS),
  (TEXT_LENGTH, None),
  (CHANNELS, None),
)


@dataclasses.dataclass(frozen=True)
class MeshConfig:
  """Sizes of the four mesh axes; one of them may be -1 (fill the rest).

  Attributes:
    data: pure data-parallel replicas (parameters replicated).
    fsdp: data-parallel ranks over which parameters are sharded.
    context: ranks over which the token sequence (latent time) is split.
    tensor: ranks over which heads / MLP width are split.
  """

  data: int = 1
  fsdp: int = -1
  context: int = 1
  tensor: int = 1

  def shape(self, num_devices: int) -> tuple[int, int, int, int]:
    """Returns the (data, fsdp, context, tensor) sizes for ``num_devices``."""
    sizes = [self.data, self.fsdp, self.context, self.tensor]
    unknown = [i for i, s in enumerate(sizes) if s == -1]
    if len(unknown) > 1:
      raise ValueError(f"MeshConfig: at most one axis may be -1, got {self}")
    if any(s == 0 or s < -1 for s in sizes):
      raise ValueError(f"MeshConfig: axis sizes must be positive or -1, got {self}")
    known = math.prod(s for s in sizes if s != -1)
    if unknown:
      if num_devices % known:
        raise ValueError(
          f"MeshConfig {self}: {num_devices} devices are not divisible by the "
          f"fixed axes' product {known}"
        )
      sizes[unknown[0]] = num_devices // known
    if math.prod(sizes) != num_devices:
      raise ValueError(
        f"MeshConfig {self} needs {math.prod(sizes)} devices, {num_devices} available"
      )
    return tuple(sizes)  # type: ignore[return-value]


def make_mesh(config: MeshConfig, devices: Sequence[jax.Device] | None = None) -> Mesh:
  """Builds a ``Mesh`` with axes ``MESH_AXES`` from ``config``."""
  devices = list(jax.devices() if devices is None else devices)
  shape = config.shape(len(devices))
  try:
    device_array = mesh_utils.create_device_mesh(shape, devices)
  except Exception:  # Fake CPU devices or odd counts: fall back to plain order.
    device_array = np.asarray(devices).reshape(shape)
  return Mesh(device_array, MESH_AXES)


def rules_dict(rules: Rules | Mapping[str, Any]) -> dict[str, Any]:
  return dict(rules.items() if isinstance(rules, Mapping) else rules)


def logical_to_spec(
  logical_axes: Sequence[str | None] | None, rules: Rules | Mapping[str, Any], mesh: Mesh | None = None
) -> PartitionSpec:
  """Maps a tuple of logical axis names to a ``PartitionSpec`` of mesh axes.

  Mesh axes of size 1 are dropped (so specs stay valid on small meshes), and a
  mesh axis already used by an earlier dimension is not reused.

  Raises:
    KeyError: a logical name has no rule.
  """
  if logical_axes is None:
    return PartitionSpec()
  table = rules_dict(rules)
  used: set[str] = set()
  out = []
  for name in logical_axes:
    if name is None:
      out.append(None)
      continue
    if name not in table:
      raise KeyError(f"no sharding rule for logical axis {name!r}; known: {sorted(table)}")
    target = table[name]
    axes = () if target is None else ((target,) if isinstance(target, str) else tuple(target))
    kept = []
    for a in axes:
      if a in used:
        continue
      if mesh is not None and mesh.shape.get(a, 1) == 1:
        continue
      kept.append(a)
      used.add(a)
    out.append(None if not kept else (kept[0] if len(kept) == 1 else tuple(kept)))
  return PartitionSpec(*out)


def _divisible_spec(spec: PartitionSpec, shape: Sequence[int], mesh: Mesh) -> PartitionSpec:
  """Drops mesh axes from dims they do not divide (e.g. a 72-wide patch dim)."""
  out = []
  for dim, entry in zip(shape, tuple(spec) + (None,) * (len(shape) - len(spec))):
    if entry is None:
      out.append(None)
      continue
    axes = (entry,) if isinstance(entry, str) else tuple(entry)
    kept, size = [], 1
    for a in axes:
      if dim % (size * mesh.shape[a]) == 0:
        kept.append(a)
        size *= mesh.shape[a]
    out.append(None if not kept else (kept[0] if len(kept) == 1 else tuple(kept)))
  return PartitionSpec(*out)


def named_sharding(
  logical_axes: Sequence[str | None] | None,
  mesh: Mesh,
  rules: Rules | Mapping[str, Any],
  shape: Sequence[int] | None = None,
) -> NamedSharding:
  """``NamedSharding`` for one array; ``shape`` drops non-dividing axes."""
  spec = logical_to_spec(logical_axes, rules, mesh)
  if shape is not None:
    spec = _divisible_spec(spec, shape, mesh)
  return NamedSharding(mesh, spec)


# --- Activation constraints under an ambient mesh -----------------------------

_CURRENT: contextvars.ContextVar[tuple[Mesh, dict[str, Any]] | None] = contextvars.ContextVar(
  "d4m_sharding", default=None
)


@contextlib.contextmanager
def use_mesh(mesh: Mesh, rules: Rules | Mapping[str, Any] = DEFAULT_RULES) -> Iterator[Mesh]:
  """Makes ``mesh`` and ``rules`` ambient for ``constrain`` while tracing."""
  token = _CURRENT.set((mesh, rules_dict(rules)))
  try:
    yield mesh
  finally:
    _CURRENT.reset(token)


def current_mesh() -> tuple[Mesh, dict[str, Any]] | None:
  """The (mesh, rules) set by ``use_mesh``, or None outside one."""
  return _CURRENT.get()


def constrain(x: jax.Array, logical_axes: Sequence[str | None]) -> jax.Array:
  """``with_sharding_constraint`` by logical names; a no-op without a mesh."""
  ctx = _CURRENT.get()
  if ctx is None:
    return x
  mesh, rules = ctx
  if mesh.size == 1:
    return x
  spec = _divisible_spec(logical_to_spec(logical_axes, rules, mesh), x.shape, mesh)
  return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))


def axis_size(logical_name: str) -> int:
  """Number of shards the ambient rules give ``logical_name`` (1 without a mesh)."""
  ctx = _CURRENT.get()
  if ctx is None:
    return 1
  mesh, rules = ctx
  spec = logical_to_spec((logical_name,), rules, mesh)
  entry = spec[0]
  if entry is None:
    return 1
  axes = (entry,) if isinstance(entry, str) else entry
  return math.prod(mesh.shape[a] for a in axes)


def tree_shardings(
  abstract_tree: Any, logical_tree: Any, mesh: Mesh, rules: Rules | Mapping[str, Any]
) -> Any:
  """``NamedSharding`` per leaf from a tree of logical-axis tuples.

  Args:
    abstract_tree: pytree of arrays or ``ShapeDtypeStruct`` (gives shapes).
    logical_tree: same structure with a tuple of logical names (or None) per
      leaf, e.g. from ``nnx.get_partition_spec``.
  """

  def one(leaf, axes):
    axes = tuple(axes) if axes is not None else (None,) * len(leaf.shape)
    return named_sharding(axes, mesh, rules, leaf.shape)

  return jax.tree.map(one, abstract_tree, logical_tree)
