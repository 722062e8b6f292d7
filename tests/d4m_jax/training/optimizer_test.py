"""make_optimizer vs a NumPy AdamW reference (zeroing, clipping, decay on 1-D), readouts, labels."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from d4m_jax.training import optimizer as opt

# A short schedule so the lr changes every step: step k must use f(k).
CONFIG = opt.OptimConfig(
  lr=1e-2, warm_up_steps=(2,), cycle_lengths=(6,), f_start=(0.1,), f_max=(1.0,), f_min=(0.2,)
)


def _params():
  rng = np.random.default_rng(1)
  return {
    "w": rng.normal(size=(4, 3)).astype(np.float32),
    "b": rng.normal(size=(3,)).astype(np.float32),  # 1-D, gets gradients
    "scale": (1.0 + rng.normal(size=(3,))).astype(np.float32),  # 1-D norm weight, zero grads
  }


def _grads():
  rng = np.random.default_rng(2)
  seq = []
  for k, mag in enumerate([30.0, 0.05, 5.0, 0.3]):  # clip active on steps 0 and 2
    g = {
      "w": (mag * rng.normal(size=(4, 3))).astype(np.float32),
      "b": (mag * rng.normal(size=(3,))).astype(np.float32),
      "scale": np.zeros(3, np.float32),
    }
    if k == 2:
      g["w"][1, 2] = np.nan
      g["b"][0] = np.inf
    seq.append(g)
  return seq


def _reference(config, params, grads):
  """Apex FusedAdam(adam_w_mode) + GradClip callback, in float64."""
  p = {k: v.astype(np.float64) for k, v in params.items()}
  m = {k: np.zeros_like(v) for k, v in p.items()}
  v = {k: np.zeros_like(x) for k, x in p.items()}
  logs = []
  for k, g in enumerate(grads):
    g = {n: np.where(np.isfinite(x), x, 0.0).astype(np.float64) for n, x in g.items()}
    bad = sum(int(np.sum(~np.isfinite(x))) for x in grads[k].values())
    norm = np.sqrt(sum(np.sum(x**2) for x in g.values()))
    coef = min(1.0, config.clip_norm / (norm + 1e-6))
    g = {n: x * coef for n, x in g.items()}
    lr = config.lr * config.lambda_linear().factor(k)
    t = k + 1
    for n in p:
      m[n] = config.b1 * m[n] + (1 - config.b1) * g[n]
      v[n] = config.b2 * v[n] + (1 - config.b2) * g[n] ** 2
      mhat = m[n] / (1 - config.b1**t)
      vhat = v[n] / (1 - config.b2**t)
      p[n] = p[n] - lr * (mhat / (np.sqrt(vhat) + config.eps) + config.weight_decay * p[n])
    logs.append({"lr": lr, "grad_norm": norm, "nonfinite": bad})
  return p, logs


def test_matches_numpy_adamw_reference():
  import optax

  params, grads = _params(), _grads()
  tx = opt.make_optimizer(CONFIG)
  p = jax.tree.map(jnp.asarray, params)
  state = tx.init(p)

  @jax.jit
  def step(p, state, g):
    updates, state = tx.update(g, state, p)
    return optax.apply_updates(p, updates), state, opt.optimizer_metrics(state)

  ref_p, ref_logs = _reference(CONFIG, params, grads)
  for k, g in enumerate(grads):
    p, state, metrics = step(p, state, jax.tree.map(jnp.asarray, g))
    # fp32 vs fp64 on O(1) values and O(1e-2) updates.
    assert float(metrics["train/lr"]) == pytest.approx(ref_logs[k]["lr"], rel=1e-6)
    assert float(metrics["train/grad_norm"]) == pytest.approx(ref_logs[k]["grad_norm"], rel=1e-5)
    assert float(metrics["train/grad_nonfinite"]) == ref_logs[k]["nonfinite"]
  for n in params:
    np.testing.assert_allclose(np.asarray(p[n]), ref_p[n], rtol=1e-5, atol=1e-6, err_msg=n)
  # Decoupled decay reaches the zero-gradient 1-D weight: it shrank by exactly
  # prod(1 - lr_k * wd), which it would not without decay on 1-D params.
  shrink = np.prod([1 - log["lr"] * CONFIG.weight_decay for log in ref_logs])
  np.testing.assert_allclose(np.asarray(p["scale"]), params["scale"] * shrink, rtol=1e-6)
  assert not np.allclose(np.asarray(p["scale"]), params["scale"], rtol=1e-5)


def test_schedule_readout_and_mu_dtype():
  tx = opt.make_optimizer(dataclasses.replace(CONFIG, mu_dtype="bfloat16"))
  p = {"w": jnp.ones((2, 2))}
  state = tx.init(p)
  # Before any update the state holds f(0); mu is bf16, nu follows the params.
  assert float(opt.optimizer_metrics(state)["train/lr"]) == pytest.approx(CONFIG.lr * 0.1, rel=1e-6)
  adam_state = state[1].inner_state[0]
  assert adam_state.mu["w"].dtype == jnp.bfloat16 and adam_state.nu["w"].dtype == jnp.float32


def test_paper_defaults_and_presets():
  c = opt.OptimConfig()
  assert c == opt.preset("v2w_2b")
  assert (c.b1, c.b2, c.eps, c.weight_decay, c.clip_norm) == (0.9, 0.99, 1e-8, 0.1, 1.0)
  assert c.lr_schedule()(0) == pytest.approx(0.6 * 2**-14.5)
  assert c.lr_schedule()(1000) == 0.0
  assert opt.preset("v2w_14b").weight_decay == 0.2 and opt.preset("t2i_2b").lr == 2.0**-15
  assert opt.preset("v2w_2b", lr=1e-3).lr == 1e-3
  const = opt.OptimConfig(schedule="constant", lr=3e-4)
  assert const.lr_schedule()(10**6) == pytest.approx(3e-4)
  with pytest.raises(KeyError, match="unknown optimizer preset"):
    opt.preset("nope")
  with pytest.raises(ValueError, match="schedule"):
    opt.OptimConfig(schedule="cosine")
  with pytest.raises(ValueError, match="mu_dtype"):
    opt.OptimConfig(mu_dtype="float7")
  hash(opt.OptimConfig(cycle_lengths=[10], warm_up_steps=[1]))  # lists normalised to tuples


def test_partitioned_labels_equal_separate_optimizers():
  params, grads = _params(), _grads()
  cfg_g = CONFIG
  cfg_d = dataclasses.replace(CONFIG, lr=3e-3, clip_norm=0.5)
  labels = {"w": "gen", "b": "disc", "scale": "disc"}
  tx = opt.make_partitioned_optimizer({"gen": cfg_g, "disc": cfg_d}, labels)
  p = jax.tree.map(jnp.asarray, params)
  state = tx.init(p)
  sep = {"gen": opt.make_optimizer(cfg_g), "disc": opt.make_optimizer(cfg_d)}
  sub = {lab: {n: p[n] for n in p if labels[n] == lab} for lab in sep}
  sep_state = {lab: sep[lab].init(sub[lab]) for lab in sep}
  for g in grads[:3]:
    g = jax.tree.map(jnp.asarray, g)
    updates, state = jax.jit(tx.update)(g, state, p)
    for lab in sep:
      g_sub = {n: g[n] for n in sub[lab]}
      u_sub, sep_state[lab] = sep[lab].update(g_sub, sep_state[lab], sub[lab])
      for n in u_sub:
        # Same ops in the same order: equal up to fusion differences.
        np.testing.assert_allclose(
          np.asarray(updates[n]), np.asarray(u_sub[n]), rtol=1e-6, atol=1e-9
        )
  metrics = opt.optimizer_metrics(state)
  names = ("lr", "grad_norm", "grad_nonfinite")
  assert set(metrics) == {f"train/{m}/{lab}" for m in names for lab in sep}
  # Labels come from the partition, not from containers the caller wraps around it.
  assert set(opt.optimizer_metrics({"opt": state})) == set(metrics)
  expected_lr = 3e-3 * cfg_d.lambda_linear().factor(2)
  assert float(metrics["train/lr/disc"]) == pytest.approx(expected_lr, rel=1e-6)
  with pytest.raises(ValueError, match=r"\['disc'\] have no OptimConfig"):
    opt.make_partitioned_optimizer({"gen": cfg_g}, labels).init(p)


def test_nnx_state_params():
  model = nnx.Linear(3, 4, rngs=nnx.Rngs(0))
  _, state = nnx.split(model, nnx.Param)
  as_dict = {"kernel": state["kernel"][...], "bias": state["bias"][...]}
  tx = opt.make_optimizer(CONFIG)
  grads = jax.tree.map(lambda x: jnp.full_like(x, 0.7), state)
  u_state, _ = tx.update(grads, tx.init(state), state)
  grads_dict = jax.tree.map(lambda x: jnp.full_like(x, 0.7), as_dict)
  u_dict, _ = tx.update(grads_dict, tx.init(as_dict), as_dict)
  assert isinstance(u_state, nnx.State)
  for n in as_dict:
    np.testing.assert_array_equal(np.asarray(u_state[n][...]), np.asarray(u_dict[n]))
