"""Per-device memory plan of the world-model train step, before anything is compiled.

``plan_memory`` predicts the bytes one device holds while ``train_step.jit_train_step`` runs:

* **state** (lives across steps, donated in place): fp32 parameters, the AdamW moments (``mu`` in
  ``mu_dtype``, ``nu`` fp32) and the fp32 power EMA. These come from the real abstract
  ``TrainState`` (``jax.eval_shape`` of the initialiser) and the real shardings
  (``train_state.state_shardings``) on an ``AbstractMesh`` of the requested size, so FSDP /
  context / tensor splitting, replicated leaves and axes that do not divide a dimension are all
  exactly as in training.
* **gradients**: one fp32 parameter-shaped tree, sharded like the parameters (XLA reduce-scatters
  each block's gradient straight into its shard).
* **saved activations**: what the scanned blocks keep for the backward pass, per block, by remat
  policy (``dit.remat_policy``), on the device's share of the tokens: batch split over
  ``data x fsdp`` (when it divides), latent time over ``context``, heads / MLP over ``tensor``.
  Every checkpointed policy keeps the block input ``[B, S, D]``; ``save_attention*`` add the
  self- and cross-attention outputs ``[B, S, D]`` (cuDNN also its fp32 softmax statistics
  ``[B, N, S]``), ``_qkv`` the post-RoPE self-attention q, k, v, ``_residual`` the two inner
  residual-stream tensors, ``_mlp`` the ``[B, S, 4D]`` pre-GELU activation.
* **working set**: the transient peak of recomputing and differentiating one block (its
  forward intermediates and their cotangents, the XLA path's ``[B, N, S, S]`` fp32 scores, one
  block's gathered weights and unreduced gradients). This term is an estimate (see
  ``working_set_bytes``); the terms above are exact counts of what the program holds.
* **optimizer update**: after the backward pass the activations are gone, but XLA-GPU
  materialises the sanitised / clipped gradients and the AdamW updates as further fp32
  parameter-shaped trees. ``OPTIMIZER_PHASE_TREES`` such trees (gradients included) is a
  calibration: it reproduces the measured H100 peaks of the 2B step (55.6 GiB fp32 Adam mu,
  51.9 GiB bf16 mu, the same for ``full`` and ``save_attention`` remat, which only an
  activation-free phase explains). XLA-CPU updates in place and never reaches it.

The step's temporaries are the larger of the backward phase (gradients + saved activations +
working set) and the optimizer phase.

``tests/d4m_jax/test_memory_plan.py`` checks the state bytes, the per-block saved bytes and the
total against ``compiled.memory_analysis()`` of the real step on fake CPU devices.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping

import jax
import jax.numpy as jnp
from jax.sharding import AbstractMesh

from d4m_jax import sharding as shd
from d4m_jax.models import dit
from d4m_jax.models.dit_config import DiTConfig
from d4m_jax.training import optimizer as optim_lib
from d4m_jax.training import train_state as ts_lib

GIB = 2**30
# fp32 parameter-shaped trees live during the optimizer update on XLA-GPU (module docstring):
# 55.6 GiB peak = 29.15 GiB state + 3.6 x 7.29 GiB gradients (cosmos_2b, one H100).
OPTIMIZER_PHASE_TREES = 3.6


@dataclasses.dataclass(frozen=True)
class Workload:
  """One training batch, global (before sharding).

  Attributes:
    batch: global batch B (clips per step).
    frames: latent frames T (93 video frames -> 24).
    height: latent height H (480p -> 54).
    width: latent width W (16:9 -> 96).
    text_tokens: text tokens X (T5: 512).
  """

  batch: int = 1
  frames: int = 24
  height: int = 54
  width: int = 96
  text_tokens: int = 512

  def __post_init__(self):
    for name in ("batch", "frames", "height", "width", "text_tokens"):
      if getattr(self, name) < 1:
        raise ValueError(f"Workload.{name} must be >= 1, got {getattr(self, name)}")


@dataclasses.dataclass(frozen=True)
class MemoryPlan:
  """Predicted bytes per device (the most loaded device; shards are even or replicated).

  Attributes:
    params: fp32 parameters.
    opt_state: AdamW mu + nu (+ scalar counters / statistics).
    ema: fp32 EMA copy (0 without EMA).
    grads: fp32 gradients.
    saved_activations: what the blocks keep for the backward pass, all blocks.
    working_set: transient peak of one block's recompute + backward (estimate).
    optimizer_phase: temporaries of the optimizer update (calibrated, see module docstring).
    per_block_saved: ``saved_activations`` of one block.
    local_batch: clips per device.
    local_tokens: tokens per device and clip (S / context).
    mesh: the (data, fsdp, context, tensor) sizes planned for.
    num_params: parameter count.
  """

  params: int
  opt_state: int
  ema: int
  grads: int
  saved_activations: int
  working_set: int
  optimizer_phase: int
  per_block_saved: int
  local_batch: int
  local_tokens: int
  mesh: Mapping[str, int]
  num_params: int

  @property
  def state(self) -> int:
    """Bytes that persist across steps (params, optimizer state, EMA)."""
    return self.params + self.opt_state + self.ema

  @property
  def backward_phase(self) -> int:
    """Temporaries at the end of the backward pass: gradients and activations."""
    return self.grads + self.saved_activations + self.working_set

  @property
  def temporaries(self) -> int:
    """Bytes that exist only during the step: the larger of its two phases."""
    return max(self.backward_phase, self.optimizer_phase)

  @property
  def total(self) -> int:
    return self.state + self.temporaries

  def rows(self) -> list[tuple[str, int]]:
    return [
      ("parameters (fp32)", self.params),
      ("optimizer state (AdamW mu, nu)", self.opt_state),
      ("EMA (fp32)", self.ema),
      ("gradients (fp32)", self.grads),
      ("saved activations (all blocks)", self.saved_activations),
      ("working set (one block, estimate)", self.working_set),
      ("optimizer update phase (calibrated)", self.optimizer_phase),
      ("total (state + larger phase)", self.total),
    ]

  def markdown(self, capacity_gib: float | None = None) -> str:
    """The plan as a markdown table (GiB per device), with headroom if ``capacity_gib``."""
    lines = ["| per device | GiB |", "|---|---|"]
    lines += [f"| {name} | {b / GIB:.2f} |" for name, b in self.rows()]
    if capacity_gib is not None:
      left = capacity_gib - self.total / GIB
      verdict = " (does not fit)" if left < 0 else ""
      lines.append(f"| headroom on {capacity_gib:g} GiB | {left:.2f}{verdict} |")
    return "\n".join(lines)


def abstract_mesh(mesh_shape: Mapping[str, int]) -> AbstractMesh:
  """An ``AbstractMesh`` with axes ``shd.MESH_AXES`` (missing axes have size 1)."""
  unknown = set(mesh_shape) - set(shd.MESH_AXES)
  if unknown:
    raise ValueError(f"mesh axes {sorted(unknown)} unknown; expected a subset of {shd.MESH_AXES}")
  sizes = tuple(int(mesh_shape.get(a, 1)) for a in shd.MESH_AXES)
  if any(s < 1 for s in sizes):
    raise ValueError(f"mesh sizes must be >= 1, got {dict(zip(shd.MESH_AXES, sizes))}")
  return AbstractMesh(sizes, shd.MESH_AXES)


def _shard_bytes(abstract_tree, sharding_tree) -> int:
  def one(leaf, sharding):
    return math.prod(sharding.shard_shape(leaf.shape)) * jnp.dtype(leaf.dtype).itemsize

  return int(sum(jax.tree.leaves(jax.tree.map(one, abstract_tree, sharding_tree))))


def _split(n: int, logical: str, mesh: AbstractMesh, rules) -> int:
  """How many ways the rules split a dimension of size n named ``logical`` (divisible axes only)."""
  spec = shd.named_sharding((logical,), mesh, rules, (n,)).spec
  entry = spec[0] if len(spec) else None
  if entry is None:
    return 1
  axes = (entry,) if isinstance(entry, str) else entry
  return math.prod(mesh.shape[a] for a in axes)


def saved_bytes_per_block(cfg: DiTConfig, batch: int, tokens: int, tensor: int, impl: str) -> int:
  """Bytes one scanned block keeps for the backward pass under ``cfg.remat_policy``.

  Args:
    cfg: the DiT config (remat policy, widths, compute dtype).
    batch: clips on this device.
    tokens: this device's tokens per clip.
    tensor: tensor-parallel size (heads and MLP width are split by it).
    impl: resolved attention kernel, "xla" or "cudnn" (cuDNN also saves softmax statistics).

  Raises:
    ValueError: policies ``none`` / ``dots`` (nothing is checkpointed by name; not modelled).
  """
  a = jnp.dtype(cfg.dtype).itemsize
  bsd = batch * tokens * cfg.model_channels * a  # one [B, S, D] tensor
  heads = batch * tokens * cfg.model_channels // tensor * a  # one [B, S, N/tp, K] tensor
  policy = cfg.remat_policy
  if policy in ("none", "dots"):
    raise ValueError(
      f"memory plan: remat policy {policy!r} keeps XLA-chosen intermediates; plan 'full' or a "
      "save_* policy"
    )
  saved = bsd  # the block input (the scan carry) under every checkpointed policy
  if policy == "full":
    return saved
  saved += 2 * heads  # self- and cross-attention outputs
  if impl == "cudnn":  # plus the fp32 log-sum-exp statistics of both attentions
    saved += 2 * batch * (cfg.num_heads // tensor) * tokens * 4
  if "qkv" in policy:
    saved += 3 * heads
  if "residual" in policy:
    saved += 2 * bsd  # after self- and cross-attention (the third is the next block's input)
  if "mlp" in policy:
    saved += batch * tokens * cfg.mlp_channels // tensor * a
  return saved


def working_set_bytes(
  cfg: DiTConfig, batch: int, tokens: int, seq: int, text: int, tensor: int, block_params: int,
  impl: str,
) -> int:
  """Estimated transient peak of recomputing and differentiating one block.

  Counted: the block's forward intermediates at the widest point (the [B, S, 4D] MLP hidden
  and its GELU output in the compute dtype, their fp32 cotangents), a handful of [B, S, D]
  fp32 cotangents / normalised inputs, the XLA attention path's [B, N, S_local, S] fp32 scores,
  probabilities and their two cotangents (cuDNN flash attention keeps none; under Ulysses the
  same count is [B, N/cp, S, S]), one block's weights gathered in
  the compute dtype and its fp32 gradient before the reduce-scatter. Buffer reuse by XLA makes
  the real peak lower or higher by a constant factor; see the tests for the measured spread.

  Args:
    cfg: the DiT config.
    batch: clips on this device.
    tokens: this device's tokens per clip (query length).
    seq: the full sequence length (key length of self-attention).
    text: text tokens.
    tensor: tensor-parallel size.
    block_params: parameters of one block.
    impl: "xla" or "cudnn".
  """
  a = jnp.dtype(cfg.dtype).itemsize
  d, f = cfg.model_channels, cfg.mlp_channels // tensor
  n = cfg.num_heads // tensor
  mlp = batch * tokens * f * (2 * a + 2 * 4)
  stream = 6 * batch * tokens * d * 4
  scores = 0
  if impl == "xla":
    scores = 4 * batch * n * tokens * (seq + text) * 4
  weights = block_params * (a + 4)
  return mlp + stream + scores + weights


def plan_memory(
  cfg: DiTConfig,
  mesh_shape: Mapping[str, int],
  workload: Workload,
  *,
  rules: shd.Rules = shd.DEFAULT_RULES,
  mu_dtype: str | None = None,
  use_ema: bool = True,
  attention_impl: str = "cudnn",
) -> MemoryPlan:
  """Predicts the per-device bytes of one train step.

  Args:
    cfg: the DiT config (its ``remat_policy`` decides the saved activations).
    mesh_shape: sizes of the mesh axes, e.g. ``{"fsdp": 16, "context": 2}``.
    workload: the global batch and latent size.
    rules: logical -> mesh axis rules (as in training).
    mu_dtype: AdamW first-moment dtype (None = fp32, as upstream).
    use_ema: whether the state carries the fp32 EMA.
    attention_impl: "cudnn" (GPU bf16) or "xla" (CPU / fp32); "auto" is not resolved here
      because the plan is usually made away from the target machine.

  Returns:
    The plan.

  Raises:
    ValueError: a latent size the patching / context split cannot divide, unknown mesh axes,
      or an attention impl other than "xla" / "cudnn".
  """
  if attention_impl not in ("xla", "cudnn"):
    raise ValueError(
      f"plan_memory: attention_impl must be 'xla' or 'cudnn', got {attention_impl!r}"
    )
  mesh = abstract_mesh(mesh_shape)
  p, pt = cfg.patch_spatial, cfg.patch_temporal
  w = workload
  if w.height % p or w.width % p or w.frames % pt:
    raise ValueError(
      f"plan_memory: latent (T, H, W) = {(w.frames, w.height, w.width)} not divisible by the "
      f"patch ({pt}, {p}, {p})"
    )
  t_tok = w.frames // pt
  cp = _split(t_tok, shd.TIME, mesh, rules)
  cp_axes = mesh.shape.get(shd.CONTEXT_AXIS, 1)
  if cp_axes > 1 and cp == 1:
    raise ValueError(f"plan_memory: {t_tok} latent frames not divisible by context {cp_axes}")
  seq = t_tok * (w.height // p) * (w.width // p)
  local_tokens = seq // cp
  local_batch = w.batch // _split(w.batch, shd.BATCH, mesh, rules)
  tensor = mesh.shape.get(shd.TENSOR_AXIS, 1)

  tx = optim_lib.make_optimizer(optim_lib.OptimConfig(mu_dtype=mu_dtype))
  init_fn = ts_lib.make_init_fn(lambda r: dit.DiT(cfg, rngs=r), tx, use_ema=use_ema)
  abstract = jax.eval_shape(init_fn, jax.random.key(0))
  shardings = ts_lib.state_shardings(abstract, tx, mesh, rules)
  params = _shard_bytes(abstract.params, shardings.params)
  opt = _shard_bytes(abstract.opt_state, shardings.opt_state)
  ema = 0 if abstract.ema is None else _shard_bytes(abstract.ema, shardings.ema)
  # Gradients: the parameter tree in fp32 (params are fp32 masters), sharded like them.
  grads = _shard_bytes(
    jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, jnp.float32), abstract.params),
    shardings.params,
  )
  num_params = dit.param_count(abstract.params)
  block_params = dit.param_count(abstract.params["blocks"]) // cfg.num_blocks
  per_block = saved_bytes_per_block(cfg, local_batch, local_tokens, tensor, attention_impl)
  working = working_set_bytes(
    cfg, local_batch, local_tokens, seq, w.text_tokens, tensor, block_params, attention_impl
  )
  return MemoryPlan(
    params=params,
    opt_state=opt,
    ema=ema,
    grads=grads,
    saved_activations=per_block * cfg.num_blocks,
    working_set=working,
    optimizer_phase=int(OPTIMIZER_PHASE_TREES * grads),
    per_block_saved=per_block,
    local_batch=local_batch,
    local_tokens=local_tokens,
    mesh=dict(mesh.shape),
    num_params=num_params,
  )


def mesh_for(devices: int, context: int = 1, tensor: int = 1, data: int = 1) -> dict[str, int]:
  """(data, fsdp, context, tensor) sizes for ``devices`` with FSDP filling the rest."""
  return dict(zip(shd.MESH_AXES, shd.MeshConfig(data, -1, context, tensor).shape(devices)))


def batch_bytes(
  workload: Workload, cfg: DiTConfig, mesh_shape: Mapping[str, int], rules=shd.DEFAULT_RULES
) -> int:
  """Per-device bytes of the fp32 input batch (latent + text), as the step receives it."""
  mesh = abstract_mesh(mesh_shape)
  w = workload
  b = w.batch // _split(w.batch, shd.BATCH, mesh, rules)
  t = w.frames // _split(w.frames, shd.TIME, mesh, rules)
  latent = b * t * w.height * w.width * cfg.in_channels * 4
  text = b * w.text_tokens * cfg.crossattn_emb_channels * 4
  return int(latent + text)

