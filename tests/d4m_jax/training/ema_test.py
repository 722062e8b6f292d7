"""Power EMA: gamma, beta(it), a 1,001-step sequence vs NumPy, fp32 storage, shardings."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jax.sharding import NamedSharding, PartitionSpec as P

from d4m_jax.training import ema

GAMMA = ema.ema_gamma(0.1)


def test_gamma_is_the_largest_real_root():
  assert GAMMA == pytest.approx(6.937204, abs=1e-5)
  s2 = 0.1**-2
  residual = GAMMA**3 + 7 * GAMMA**2 + (16 - s2) * GAMMA + (12 - s2)
  assert abs(residual) < 1e-9
  assert ema.EMAConfig().gamma == GAMMA
  with pytest.raises(ValueError, match="positive"):
    ema.ema_gamma(0.0)


def test_beta_values():
  assert ema.ema_beta(0, GAMMA) == 0.0
  # Spec values are rounded to the digits given (cosmos_dit.md section 11.4).
  assert ema.ema_beta(10, GAMMA) == pytest.approx(0.469, abs=5e-4)
  assert ema.ema_beta(100, GAMMA) == pytest.approx(0.924, abs=5e-4)
  assert ema.ema_beta(1000, GAMMA) == pytest.approx(0.9921, abs=5e-5)
  assert ema.ema_beta(10_000, GAMMA) == pytest.approx(0.99921, abs=5e-6)
  its = np.array([1, 2, 10, 100, 1000, 10_000, 1_000_000])
  closed = (1 - 1 / (its + 1.0)) ** (GAMMA + 1)
  host = np.array([ema.ema_beta(int(i), GAMMA) for i in its])
  np.testing.assert_allclose(host, closed, rtol=1e-12)
  beta, one_minus = jax.jit(ema.ema_decay, static_argnums=1)(jnp.asarray(its, jnp.int32), GAMMA)
  np.testing.assert_allclose(np.asarray(beta), closed, rtol=1e-6)
  # 1 - beta is computed with expm1, so it keeps fp32 *relative* precision even
  # at 1e6 steps where 1 - beta ~ 8e-6 (a plain 1 - beta in fp32 would be ~1% off).
  np.testing.assert_allclose(np.asarray(one_minus), 1 - closed, rtol=1e-5)
  # iteration_shift shifts the counter; negative shifted iterations give 0.
  assert ema.ema_beta(0, GAMMA, iteration_shift=5) == ema.ema_beta(5, GAMMA)
  assert float(jax.jit(ema.ema_beta, static_argnums=(1, 2))(jnp.int32(3), GAMMA, -5)) == 0.0


def test_ema_sequence_matches_numpy_reference():
  rng = np.random.default_rng(0)
  steps = 1001
  drift = np.linspace(0, 2, steps, dtype=np.float32)[:, None, None]
  seq_w = rng.normal(size=(steps, 3, 4)).astype(np.float32) + drift
  seq_n = jnp.asarray(rng.normal(size=(steps, 4)), jnp.bfloat16)  # bf16 params
  params_seq = {"w": jnp.asarray(seq_w), "norm": seq_n}

  def body(e, xs):
    it, p = xs
    e = ema.update_ema(e, p, it, GAMMA)
    return e, e

  init = ema.init_ema(jax.tree.map(lambda x: x[0], params_seq))
  run = jax.jit(lambda e, xs: jax.lax.scan(body, e, xs))
  _, history = run(init, (jnp.arange(steps), params_seq))
  assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(history))

  ref = {k: np.asarray(v, np.float64) for k, v in params_seq.items()}  # bf16 values, exactly
  e = {k: v[0].copy() for k, v in ref.items()}
  checked = 0
  for it in range(steps):
    b = 0.0 if it < 1 else (1 - 1 / (it + 1)) ** (GAMMA + 1)
    e = {k: b * e[k] + (1 - b) * ref[k][it] for k in e}
    if it in (0, 500, 999, 1000):
      for k in e:
        # fp32 recurrence over <= 1,000 steps vs float64: errors stay ~1e-6.
        np.testing.assert_allclose(np.asarray(history[k][it]), e[k], rtol=1e-5, atol=1e-5)
      checked += 1
  assert checked == 4
  # Step 0 copies the params exactly (beta = 0).
  np.testing.assert_array_equal(np.asarray(history["w"][0]), seq_w[0])


def test_fp32_storage_and_sharding_preserved():
  mesh = jax.make_mesh((2, 4), ("a", "b"))
  params = {
    "kernel": jax.device_put(jnp.ones((8, 16), jnp.bfloat16), NamedSharding(mesh, P("a", "b"))),
    "scale": jax.device_put(jnp.full((16,), 2.0, jnp.bfloat16), NamedSharding(mesh, P("b"))),
  }
  e = ema.init_ema(params)
  for k in params:
    assert e[k].dtype == jnp.float32
    assert e[k].sharding == params[k].sharding
  new = jax.jit(ema.update_ema, static_argnums=3)(e, params, jnp.int32(7), GAMMA)
  for k in params:
    assert new[k].dtype == jnp.float32
    assert new[k].sharding.is_equivalent_to(params[k].sharding, params[k].ndim)


def test_nnx_state_and_errors():
  model = nnx.Linear(3, 4, rngs=nnx.Rngs(0))
  _, state = nnx.split(model, nnx.Param)
  e = ema.init_ema(state)
  assert isinstance(e, nnx.State)
  shifted = jax.tree.map(lambda p: p + 1.0, state)
  new = ema.update_ema(e, shifted, 1, GAMMA)
  b = ema.ema_beta(1, GAMMA)
  old_k, new_k, shifted_k = (np.asarray(t["kernel"][...]) for t in (state, new, shifted))
  np.testing.assert_allclose(new_k, b * old_k + (1 - b) * shifted_k, rtol=1e-6)
  with pytest.raises(TypeError, match=r"\['count'\].*int32"):
    ema.init_ema({"w": jnp.ones(2), "count": jnp.int32(0)})
  with pytest.raises(TypeError, match=r"ema leaf \['w'\] is bfloat16"):
    ema.update_ema({"w": jnp.ones(2, jnp.bfloat16)}, {"w": jnp.ones(2)}, 3, GAMMA)
  with pytest.raises(ValueError, match="trees differ"):
    ema.update_ema({"w": jnp.ones(2)}, {"v": jnp.ones(2)}, 3, GAMMA)
