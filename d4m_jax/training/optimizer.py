"""AdamW with Cosmos's gradient handling, the lambda-linear schedule, and log readouts.

Upstream (``cosmos_dit.md`` section 11.1) trains the DiT with Apex ``FusedAdam``
in AdamW mode (decoupled weight decay, bias correction) as one parameter group:
every trainable parameter is decayed, 1-D norm weights included. Before each
step the ``GradClip`` callback sets NaN / +-inf gradient entries to 0 and then
clips the global L2 norm with ``torch.nn.utils.clip_grad_norm_`` semantics:
``g *= min(1, max_norm / (norm + 1e-6))``.

``make_optimizer`` builds the same update as an optax chain:

  1. ``sanitize_and_clip``: zero non-finite entries, record the global norm
     (after zeroing, before clipping: the number upstream logs) and the count of
     zeroed entries, then scale by ``min(1, clip / (norm + 1e-6))``;
  2. ``optax.adamw`` wrapped in ``optax.inject_hyperparams``, so the learning
     rate the schedule gave each step sits in the optimizer state for logging.

Parameters passed to the optimizer should be the fp32 master weights (upstream
keeps fp32 masters and casts to bf16 for compute); the moments follow the
parameter dtype unless ``mu_dtype`` is set.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import optax

from d4m_jax.training import schedules

# Torch's clip_grad_norm_ adds this to the norm before dividing.
_CLIP_EPS = 1e-6


@dataclasses.dataclass(frozen=True)
class OptimConfig:
  """AdamW + clipping + schedule settings; defaults are the paper recipe (V2W 2B).

  Attributes:
    lr: base learning rate that the schedule factor multiplies (2^-14.5).
    b1: Adam first-moment decay.
    b2: Adam second-moment decay (Cosmos uses 0.99, not torch's 0.999).
    eps: Adam epsilon, added to sqrt of the bias-corrected second moment.
    weight_decay: decoupled decay coefficient (scaled by the lr), on all params.
    clip_norm: global-norm clip threshold; None disables clipping.
    schedule: "lambda_linear" (the fields below) or "constant" (f = 1).
    warm_up_steps: lambda-linear W_c per cycle.
    cycle_lengths: lambda-linear L_c per cycle.
    f_start: lambda-linear factor at the start of each warm-up.
    f_max: lambda-linear peak factor per cycle.
    f_min: lambda-linear final factor per cycle.
    mu_dtype: dtype name for the first moment (e.g. "bfloat16" halves its
      memory); None keeps the parameter dtype.
  """

  lr: float = 2.0**-14.5
  b1: float = 0.9
  b2: float = 0.99
  eps: float = 1e-8
  weight_decay: float = 0.1
  clip_norm: float | None = 1.0
  schedule: str = "lambda_linear"
  warm_up_steps: Sequence[int] = (0,)
  cycle_lengths: Sequence[int] = (1000,)
  f_start: Sequence[float] = (1e-6,)
  f_max: Sequence[float] = (0.6,)
  f_min: Sequence[float] = (0.0,)
  mu_dtype: str | None = None

  def __post_init__(self):
    if self.schedule not in ("lambda_linear", "constant"):
      raise ValueError(
        f"OptimConfig.schedule: expected 'lambda_linear' or 'constant', got {self.schedule!r}"
      )
    if self.clip_norm is not None and not self.clip_norm > 0:
      raise ValueError(
        f"OptimConfig.clip_norm: expected a positive float or None, got {self.clip_norm!r}"
      )
    if self.mu_dtype is not None:
      try:
        jnp.dtype(self.mu_dtype)
      except TypeError as e:
        raise ValueError(f"OptimConfig.mu_dtype: unknown dtype {self.mu_dtype!r}") from e
    # Normalise list fields (ConfigDict gives lists) to tuples so the config is
    # hashable; LambdaLinear validates lengths and values.
    ll = self.lambda_linear()
    for name in ("warm_up_steps", "cycle_lengths", "f_start", "f_max", "f_min"):
      object.__setattr__(self, name, getattr(ll, name))

  def lambda_linear(self) -> schedules.LambdaLinear:
    """The schedule fields as a ``LambdaLinear`` (ignores ``schedule``)."""
    return schedules.LambdaLinear(
      warm_up_steps=self.warm_up_steps,
      cycle_lengths=self.cycle_lengths,
      f_start=self.f_start,
      f_max=self.f_max,
      f_min=self.f_min,
    )

  def lr_schedule(self) -> schedules.Schedule:
    """``step -> lr`` (see ``schedules.lambda_linear_schedule``)."""
    if self.schedule == "constant":
      return schedules.lambda_linear_schedule(self.lr, schedules.CONSTANT)
    return schedules.lambda_linear_schedule(self.lr, self.lambda_linear())


def _recipe(lr: float, weight_decay: float, f_max: float) -> OptimConfig:
  return OptimConfig(
    lr=lr,
    weight_decay=weight_decay,
    warm_up_steps=(0,),
    cycle_lengths=(1000,),
    f_max=(f_max,),
    f_min=(0.0,),
  )


# Published Cosmos-Predict2 post-training recipes (cosmos_dit.md section 11.3);
# all use warm-up 0 and one 1,000-step cycle decaying to 0. "v2w_2b" is the
# paper's recipe and equals OptimConfig().
PRESETS: Mapping[str, OptimConfig] = {
  "v2w_2b": _recipe(2.0**-14.5, 0.1, 0.6),
  "v2w_14b": _recipe(2.0**-14.5, 0.2, 0.25),
  "t2i_2b": _recipe(2.0**-15, 0.1, 0.17),
  "t2i_14b": _recipe(2.0**-14.5, 0.2, 0.4),
}


def preset(name: str, **overrides: Any) -> OptimConfig:
  """A published recipe from ``PRESETS`` with optional field overrides."""
  if name not in PRESETS:
    raise KeyError(f"unknown optimizer preset {name!r}; known: {sorted(PRESETS)}")
  return dataclasses.replace(PRESETS[name], **overrides)


class GradStatsState(NamedTuple):
  """State of ``sanitize_and_clip``: statistics of the last gradients it saw.

  Attributes:
    grad_norm: float32 scalar, global L2 norm after zeroing non-finite entries
      and before clipping.
    nonfinite_count: float32 scalar, number of NaN / inf entries zeroed (float
      so that a 10B-parameter tree cannot overflow it).
  """

  grad_norm: jax.Array
  nonfinite_count: jax.Array


def sanitize_and_clip(max_norm: float | None) -> optax.GradientTransformation:
  """Zeroes non-finite gradient entries, then clips the global norm (torch style).

  Args:
    max_norm: clip threshold; None only zeroes and records the norm.

  Returns:
    A transformation whose state is a ``GradStatsState``.
  """

  def init_fn(params):
    del params
    return GradStatsState(jnp.zeros([], jnp.float32), jnp.zeros([], jnp.float32))

  def update_fn(updates, state, params=None):
    del state, params
    leaves, treedef = jax.tree.flatten(updates)
    finite = [jnp.isfinite(g) for g in leaves]
    bad = sum((jnp.sum(~f).astype(jnp.float32) for f in finite), jnp.zeros([], jnp.float32))
    leaves = [jnp.where(f, g, jnp.zeros([], g.dtype)) for g, f in zip(leaves, finite)]
    # Sum squares in fp32 even for bf16 gradients.
    zero = jnp.zeros([], jnp.float32)
    sq = sum((jnp.sum(jnp.square(g.astype(jnp.float32))) for g in leaves), zero)
    norm = jnp.sqrt(sq)
    if max_norm is not None:
      scale = jnp.minimum(1.0, max_norm / (norm + _CLIP_EPS))
      leaves = [(g * scale).astype(g.dtype) for g in leaves]
    return jax.tree.unflatten(treedef, leaves), GradStatsState(norm, bad)

  return optax.GradientTransformation(init_fn, update_fn)


def make_optimizer(config: OptimConfig) -> optax.GradientTransformation:
  """Cosmos-style AdamW: non-finite zeroing, global-norm clip, decoupled decay, schedule.

  Works on any parameter pytree (dicts, ``nnx.State``); decay applies to all
  leaves, 1-D ones included, as upstream's single parameter group does.

  Args:
    config: optimizer settings.

  Returns:
    ``optax.chain(sanitize_and_clip, inject_hyperparams(adamw))``. Read the
    logged values with ``optimizer_metrics(opt_state)``.
  """
  mu_dtype = None if config.mu_dtype is None else jnp.dtype(config.mu_dtype)
  inject = optax.inject_hyperparams(
    optax.adamw, static_args=("mu_dtype",), hyperparam_dtype=jnp.float32
  )
  adamw = inject(
    learning_rate=config.lr_schedule(),
    b1=config.b1,
    b2=config.b2,
    eps=config.eps,
    weight_decay=config.weight_decay,
    mu_dtype=mu_dtype,
  )
  return optax.chain(sanitize_and_clip(config.clip_norm), adamw)


def make_partitioned_optimizer(
  configs: Mapping[str, OptimConfig], param_labels: Any | Callable[[Any], Any]
) -> optax.GradientTransformation:
  """One ``make_optimizer`` per label via ``optax.partition`` (e.g. generator / discriminator).

  Each label's transformation sees only its own leaves, so clipping, the
  recorded grad norm and the schedule are per label, like separate torch
  optimizers.

  Args:
    configs: label -> settings.
    param_labels: a pytree of labels with the params' structure, or a function
      params -> such a pytree.

  Returns:
    The partitioned transformation. ``optimizer_metrics`` reports
    ``lr/<label>`` and ``grad_norm/<label>``.

  Raises:
    ValueError: (at ``init``/``update``) a leaf's label has no config.
  """
  known = set(configs)

  def labels_fn(params):
    labels = param_labels(params) if callable(param_labels) else param_labels
    unknown = {lab for lab in jax.tree.leaves(labels)} - known
    if unknown:
      raise ValueError(
        f"param labels {sorted(map(str, unknown))} have no OptimConfig; known: {sorted(known)}"
      )
    return labels

  return optax.partition({k: make_optimizer(c) for k, c in configs.items()}, labels_fn)


def _label_of(path: tuple) -> str:
  # optax.partition keeps each label's state in PartitionState.inner_states[label].
  for key, nxt in zip(path, path[1:]):
    if isinstance(key, jax.tree_util.GetAttrKey) and key.name == "inner_states":
      if isinstance(nxt, jax.tree_util.DictKey):
        return str(nxt.key)
  return jax.tree_util.keystr(path)  # Not partitioned: the full path keeps keys unique.


def optimizer_metrics(opt_state: Any, prefix: str = "train/") -> dict[str, jax.Array]:
  """Learning rate, pre-clip grad norm and non-finite count from an optimizer state.

  After ``tx.update`` at step k these describe that step: the lr the schedule
  gave for count k and the norm of the gradients that update saw. Jittable.

  Args:
    opt_state: state of ``make_optimizer`` or ``make_partitioned_optimizer``.
    prefix: prepended to every key.

  Returns:
    ``{prefix + "lr", prefix + "grad_norm", prefix + "grad_nonfinite"}`` as
    float32 scalars; with several labels each key gets a ``/<label>`` suffix.

  Raises:
    ValueError: the state holds no ``GradStatsState`` (not from this module).
  """
  inject_types = (optax.InjectHyperparamsState, optax.InjectStatefulHyperparamsState)
  is_node = lambda x: isinstance(x, (GradStatsState,) + inject_types)
  nodes = jax.tree_util.tree_flatten_with_path(opt_state, is_leaf=is_node)[0]
  stats = [(p, s) for p, s in nodes if isinstance(s, GradStatsState)]
  # hyperparams holds the value used by the last update; hyperparams_states
  # (same key) only holds the schedule's own counter.
  lrs = [(p, s.hyperparams["learning_rate"]) for p, s in nodes if isinstance(s, inject_types)]
  if not stats:
    raise ValueError(
      "optimizer_metrics: opt_state has no GradStatsState; build it with make_optimizer"
    )
  multi = len(stats) > 1
  out = {}
  for path, s in stats:
    suffix = f"/{_label_of(path)}" if multi else ""
    out[f"{prefix}grad_norm{suffix}"] = s.grad_norm
    out[f"{prefix}grad_nonfinite{suffix}"] = s.nonfinite_count
  for path, lr in lrs:
    suffix = f"/{_label_of(path)}" if multi else ""
    out[f"{prefix}lr{suffix}"] = jnp.asarray(lr, jnp.float32)
  return out
