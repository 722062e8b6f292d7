"""Loss gradients, the sharded jitted train step and the trainer-facing action-model pieces."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jax.sharding import PartitionSpec as P

from d4m_jax import sharding as shd
from d4m_jax.act import config as act_config
from d4m_jax.act import model, train

# Dropout on, so the training forward is the one ACT trains with.
TINY = dataclasses.replace(act_config.get_config("tiny"), dropout=0.1)
# RBG keys: XLA-CPU compiles the parameter initialiser several times faster than with threefry.
KEY = jax.random.key(0, impl="unsafe_rbg")


def _check_gradients(grads):
  flat = nnx.to_flat_state(grads)
  bad = [path for path, g in flat if not bool(jnp.all(jnp.isfinite(g[...])))]
  assert not bad, f"non-finite gradients: {bad}"
  dead = [path for path, g in flat if not bool(jnp.any(g[...] != 0))]
  # DETR's decoder starts from zero targets and zero biases: at initialisation the first
  # layer's self-attention sees only zeros (q, k, v projections and the post-norm scale get no
  # gradient until the biases move). Everything else must be reached.
  first_self_attn = lambda p: p[:3] == ("decoder", "layers", 0) and p[3] in ("self_attn", "norm1")
  others = [p for p in dead if not first_self_attn(p)]
  assert not others, f"parameters without gradient: {others}"


def test_sharded_step_matches_single_device_and_overfits():
  """One test so the model's forward / backward compile once per layout (CPU compile time)."""
  mesh = shd.make_mesh(shd.MeshConfig(data=2, fsdp=4))
  rules = shd.DEFAULT_RULES
  optim = train.default_optim_config(lr=3e-3)  # ACT's 1e-5 is far too slow for 30 steps
  state, shardings, _, pieces = train.init_train_state(TINY, optim, mesh, rules, KEY)

  # Parameters carry the shardings their logical names give: D over fsdp, norms replicated.
  layer = state.params["encoder"]["layers"][0]
  assert layer["ff"]["linear1"]["kernel"][...].sharding.spec == P("fsdp", None)
  assert layer["ff"]["linear2"]["kernel"][...].sharding.spec == P(None, "fsdp")
  assert state.params["query_embed"][...].sharding.spec == P(None, "fsdp")
  assert state.params["vision"]["stem_conv"]["kernel"][...].sharding.spec == P(
    None, None, None, "fsdp")
  assert layer["norm1"]["scale"][...].sharding.is_fully_replicated
  mu = state.opt_state[1].inner_state[0].mu  # AdamW's first moment follows its parameter
  assert mu["query_embed"][...].sharding.spec == P(None, "fsdp")

  batch = train.example_batch(TINY, 8, seed=1)
  # Targets the inputs determine (the proprio vector, repeated over the chunk), so fitting them
  # must beat any constant chunk; random targets would only be learned down to their median.
  batch["actions"] = np.repeat(batch["proprio"][:, None, :TINY.action_dim], TINY.chunk_size, 1)
  valid = batch["actions"][~batch["is_pad"]]
  constant_l1 = float(np.abs(valid - np.median(valid, axis=0)).mean())  # best constant: median
  rng = jax.random.key(7)
  # The first step's loss and gradients on one device, before the state is donated.
  params0 = jax.device_get(state.params)
  loss_fn = train.make_loss_fn(pieces.graphdef, TINY)
  (single, metrics), grads = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))(
    params0, batch, jax.random.fold_in(rng, 0))
  np.testing.assert_allclose(single, metrics["train/l1"] + TINY.kl_weight * metrics["train/kl"],
                             rtol=1e-6)
  assert float(metrics["train/kl"]) >= 0.0
  _check_gradients(grads)

  step = train.build_train_step(pieces, shardings, mesh, rules, {k: v.shape for k, v in
                                                                  batch.items()})
  b_shardings = {k: shd.named_sharding((shd.BATCH,), mesh, rules, v.shape)
                 for k, v in batch.items()}
  dev_batch = {k: jax.device_put(v, b_shardings[k]) for k, v in batch.items()}
  assert dev_batch["images"].sharding.spec[0] == ("data", "fsdp")
  losses, l1 = [], []
  for _ in range(30):
    state, metrics = step(state, dev_batch, rng)
    losses.append(float(metrics["train/loss"]))
    l1.append(float(metrics["train/l1"]))
  # Same numbers sharded and on one device; 1e-4 relative covers reduction-order differences.
  np.testing.assert_allclose(losses[0], float(single), rtol=1e-4)
  assert all(np.isfinite(losses))
  # A fixed batch of 8 is memorised quickly at lr 1e-3: the loss at least halves in 30 steps.
  # Measured (CPU, 8 fake devices): loss 134 -> 2.9 (mostly the KL term collapsing to the
  # prior), L1 1.28 -> 0.36 against 0.60 for the best constant chunk.
  assert losses[-1] < 0.1 * losses[0], losses
  assert l1[-1] < 0.8 * constant_l1, (l1, constant_l1)
  assert int(state.step) == 30
  assert state.params["query_embed"][...].sharding.spec == P(None, "fsdp")


def test_eval_fn_and_batch_axes_fit_the_trainer():
  # trainer.train itself runs these pieces in tests/experiments/test_act_experiments.py (slow);
  # here only their contract: deterministic eval metrics the console shows, one axis list per key.
  cfg = dataclasses.replace(TINY, use_imagination=False)
  pieces = train.build_training(cfg)
  _, abstract = model.init_abstract(cfg)
  batch = train.example_batch(cfg, 8, seed=2)
  assert set(batch) == set(pieces.batch_logical)
  out = jax.eval_shape(pieces.eval_fn, abstract, batch)
  assert set(out) == {"eval/loss", "eval/l1", "eval/kl"}
  assert all(v.shape == () for v in out.values())


def test_loss_needs_targets():
  graphdef, abstract = model.init_abstract(TINY)
  loss_fn = train.make_loss_fn(graphdef, TINY)
  batch = train.example_batch(TINY, 2, train=False)
  with pytest.raises(ValueError, match="no 'actions'"):
    jax.eval_shape(loss_fn, abstract, batch, jax.random.key(0))


def test_batch_logical_and_optimizer_defaults():
  assert set(train.batch_logical(TINY)) == {"images", "imagined", "proprio", "text", "actions",
                                            "is_pad"}
  no_imag = dataclasses.replace(TINY, use_imagination=False)
  assert "imagined" not in train.batch_logical(no_imag)
  opt = train.default_optim_config()
  assert (opt.lr, opt.weight_decay, opt.b2, opt.schedule) == (1e-5, 1e-4, 0.999, "constant")
