"""Training pieces of the action model for ``d4m_jax.training.trainer.train``.

The action model reuses the world model's training stack unchanged: ``train_state`` (state and
shardings from the logical axis names on every parameter), ``train_step.make_train_step`` /
``jit_train_step`` (one donated, explicitly sharded step) and ``optimizer.make_optimizer``. This
module supplies what is specific to the action model: its loss, its eval loss, the logical axes
of its batch, and ACT's optimiser defaults. ``build_training`` bundles what ``trainer.train``
takes::

  pieces = build_training(cfg, optim_cfg)
  trainer.train(workdir=..., config=..., mesh=mesh, rules=rules, init_fn=pieces.init_fn,
                optimizer=pieces.optimizer, step_fn=pieces.step_fn, dataset=dataset,
                batch_logical=pieces.batch_logical, eval_fn=pieces.eval_fn, eval_batch=...)
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping

import jax
import numpy as np
import optax
from jax.sharding import Mesh

from d4m_jax import sharding as shd
from d4m_jax.act import losses
from d4m_jax.act import model as model_lib
from d4m_jax.act.config import ActConfig
from d4m_jax.training import ema as ema_lib
from d4m_jax.training import optimizer as optim_lib
from d4m_jax.training import train_state as ts_lib
from d4m_jax.training import train_step as step_lib


def example_batch(cfg: ActConfig, batch_size: int, seed: int = 0, *, train: bool = True,
                  text_len: int = 6) -> dict[str, np.ndarray]:
  """Random host arrays that follow the input contract (for shape checks and benchmarks).

  Frames are uniform uint8, proprio / actions / text standard normal; the last two text rows
  are zero (padding) and the last quarter of every chunk is padding.

  Args:
    cfg: model config.
    batch_size: B.
    seed: NumPy seed.
    train: include the ``actions`` / ``is_pad`` targets.
    text_len: L rows of instruction embedding.
  """
  r = np.random.default_rng(seed)
  b, c, hw = batch_size, cfg.chunk_size, cfg.image_size
  text = r.standard_normal((b, text_len, cfg.text_dim)).astype(np.float32)
  text[:, max(text_len - 2, 1):] = 0.0
  batch = {
    "images": r.integers(0, 256, (b, cfg.num_frames, len(cfg.cameras), hw, hw, 3), np.uint8),
    "proprio": r.standard_normal((b, cfg.proprio_dim)).astype(np.float32),
    "text": text,
  }
  if cfg.use_imagination:
    hi = cfg.imagined_size
    batch["imagined"] = r.integers(0, 256, (b, cfg.num_imagined, hi, hi, 3), np.uint8)
  if train:
    batch["actions"] = r.standard_normal((b, c, cfg.action_dim)).astype(np.float32)
    batch["is_pad"] = np.broadcast_to(np.arange(c) >= c - c // 4, (b, c)).copy()
  return batch


def default_optim_config(**overrides: Any) -> optim_lib.OptimConfig:
  """ACT's optimiser (``training_stack.md`` 2.1 / 2.2) as an ``OptimConfig``.

  AdamW at a constant lr 1e-5, betas (0.9, 0.999), weight decay 1e-4 on every parameter (ACT's
  two groups share one lr here, as LeRobot's defaults do), and LeRobot's global-norm clip 10
  (the original has none; the clip only guards the first steps of a from-scratch backbone).
  """
  fields = dict(lr=1e-5, b1=0.9, b2=0.999, eps=1e-8, weight_decay=1e-4, clip_norm=10.0,
                schedule="constant")
  fields.update(overrides)
  return optim_lib.OptimConfig(**fields)


def batch_logical(cfg: ActConfig) -> dict[str, tuple]:
  """Logical axes per batch entry: every entry splits its leading B over (data, fsdp)."""
  keys = ["images", "proprio", "text", "actions", "is_pad"]
  if cfg.use_imagination:
    keys.append("imagined")
  return {k: (shd.BATCH,) for k in keys}


def _targets(batch: Mapping[str, jax.Array]):
  for k in ("actions", "is_pad"):
    if k not in batch:
      raise ValueError(f"action-model loss: batch has no {k!r} (needed as the target); "
                       f"keys: {sorted(batch)}")
  return batch["actions"], batch["is_pad"]


def make_loss_fn(graphdef, cfg: ActConfig):
  """``loss_fn(params, batch, rng) -> (loss, metrics)`` for ``make_train_step``.

  Dropout is on and the CVAE latent is sampled from the posterior (ACT's training forward).
  Metrics: ``train/l1``, ``train/kl`` (``train/loss`` is added by the step).
  """

  def loss_fn(params, batch, rng):
    actions, is_pad = _targets(batch)
    out = model_lib.apply(graphdef, params, batch, rng=rng, train=True)
    return losses.act_loss(out, actions, is_pad, cfg.kl_weight)

  return loss_fn


def make_eval_fn(graphdef, cfg: ActConfig, seed: int = 0):
  """Deterministic ``eval_fn(params, batch) -> {"eval/loss", "eval/l1", "eval/kl"}``.

  No dropout; the posterior sample uses a fixed key (as ACT's validation pass, which feeds the
  actions too), so two parameter sets are compared on the same noise.
  """

  def eval_fn(params, batch):
    actions, is_pad = _targets(batch)
    out = model_lib.apply(graphdef, params, batch, rng=jax.random.key(seed), train=False)
    loss, m = losses.act_loss(out, actions, is_pad, cfg.kl_weight)
    return {"eval/loss": loss, "eval/l1": m["train/l1"], "eval/kl": m["train/kl"]}

  return eval_fn


@dataclasses.dataclass(frozen=True)
class TrainPieces:
  """Everything ``trainer.train`` needs besides the mesh, rules, data and loop config.

  Attributes:
    graphdef: the model's static graph (merge with ``state.params`` for inference).
    optimizer: the optax transformation.
    init_fn: pure ``rng -> TrainState``.
    step_fn: pure ``(state, batch, rng) -> (state, metrics)``.
    eval_fn: pure ``(params, batch) -> metrics``.
    batch_logical: logical axes per batch entry.
  """

  graphdef: Any
  optimizer: optax.GradientTransformation
  init_fn: Callable
  step_fn: Callable
  eval_fn: Callable
  batch_logical: dict


def build_training(cfg: ActConfig, optim_cfg: optim_lib.OptimConfig | None = None,
                   ema_rate: float | None = None) -> TrainPieces:
  """The action model's loss, optimiser, initialiser and step.

  Args:
    cfg: model config.
    optim_cfg: optimiser settings (default ``default_optim_config()``).
    ema_rate: power-EMA sigma_rel (``ema.ema_gamma``), or None for no EMA.
  """
  optimizer = optim_lib.make_optimizer(optim_cfg or default_optim_config())
  graphdef, _ = model_lib.init_abstract(cfg)
  init_fn = ts_lib.make_init_fn(lambda rngs: model_lib.ActionModel(cfg, rngs=rngs), optimizer,
                                use_ema=ema_rate is not None)
  gamma = None if ema_rate is None else ema_lib.ema_gamma(ema_rate)
  step_fn = step_lib.make_train_step(make_loss_fn(graphdef, cfg), optimizer, gamma)
  return TrainPieces(graphdef=graphdef, optimizer=optimizer, init_fn=init_fn, step_fn=step_fn,
                     eval_fn=make_eval_fn(graphdef, cfg), batch_logical=batch_logical(cfg))


def init_train_state(cfg: ActConfig, optim_cfg: optim_lib.OptimConfig | None, mesh: Mesh,
                     rules: shd.Rules, rng: jax.Array, ema_rate: float | None = None):
  """A train state created directly in its shardings.

  Returns:
    ``(state, shardings, abstract_state, pieces)``: see ``train_state.create_train_state``;
    ``pieces`` is the ``TrainPieces`` the state belongs to.
  """
  pieces = build_training(cfg, optim_cfg, ema_rate)
  state, shardings, abstract = ts_lib.create_train_state(pieces.init_fn, pieces.optimizer, rng,
                                                         mesh, rules)
  return state, shardings, abstract, pieces


def build_train_step(pieces: TrainPieces, state_shardings, mesh: Mesh, rules: shd.Rules,
                     batch_shapes: Mapping[str, tuple]):
  """The jitted, donated step ``(state, batch, rng) -> (state, metrics)`` for this mesh.

  Args:
    pieces: from ``build_training`` / ``init_train_state``.
    state_shardings: from ``init_train_state``.
    mesh, rules: the device mesh and logical rules.
    batch_shapes: shape per batch entry (e.g. ``{k: v.shape for k, v in batch.items()}``).
  """
  b_shardings = step_lib.batch_sharding(pieces.batch_logical, mesh, rules, batch_shapes)
  return step_lib.jit_train_step(pieces.step_fn, state_shardings, b_shardings, mesh, rules)
