"""Tests of the rectified-flow EDM preconditioning (cosmos_dit.md section 5)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from d4m_jax.diffusion import preconditioning as pc

# Spans the sampler (0.002..80) and the training high branch (up to 1e5).
SIGMAS = np.geomspace(2e-3, 1e5, 41).astype(np.float32)


def _latent(key, shape=(len(SIGMAS), 2, 3, 3, 4)):
  return pc.standard_normal(jax.random.key(key), shape)


def test_coefficients_identities():
  pre = pc.rf_preconditioning(jnp.asarray(SIGMAS))
  s = SIGMAS.astype(np.float64)
  # float32 rounding of simple rational expressions: a few ulps.
  np.testing.assert_allclose(pre.c_skip, 1 / (1 + s), rtol=1e-6)
  np.testing.assert_allclose(pre.c_out, -s / (1 + s), rtol=1e-6)
  np.testing.assert_array_equal(pre.c_in, pre.c_skip)
  np.testing.assert_array_equal(pre.c_noise, -pre.c_out)
  # c_skip + c_noise = 1 (the RF interpolation weights sum to one).
  np.testing.assert_allclose(pre.c_skip + pre.c_noise, 1.0, rtol=1e-6)
  assert np.all(pre.c_noise > 0) and np.all(pre.c_noise < 1)
  assert np.all(np.diff(np.asarray(pre.c_noise)) >= 0)  # monotone in sigma


def test_t_sigma_round_trip():
  s = jnp.asarray(SIGMAS[SIGMAS <= 1e3])
  # 1 - t has relative error ~ulp/(1 - t) ~ 1e-7 * (1 + sigma); 1e3 keeps it < 1e-3.
  np.testing.assert_allclose(pc.t_to_sigma(pc.sigma_to_t(s)), s, rtol=2e-4)


def test_net_input_is_rf_interpolant():
  x0, eps = _latent(0), _latent(1)
  sigma = jnp.asarray(SIGMAS)
  x_sigma = pc.add_noise(x0, sigma, eps)
  pre = pc.rf_preconditioning(pc.expand_sigma(sigma))
  t = pc.expand_sigma(pc.sigma_to_t(sigma))
  # Both sides are O(|x0| + |eps|) ~ 5 with float32 rounding of a few ops: ~1e-6 absolute.
  np.testing.assert_allclose(pre.c_in * x_sigma, (1 - t) * x0 + t * eps, atol=5e-6)


def test_x0_exact_when_net_predicts_true_velocity():
  x0, eps = _latent(2), _latent(3)
  sigma = jnp.asarray(SIGMAS)
  x_sigma = pc.add_noise(x0, sigma, eps)
  f = pc.velocity_target(x0, eps)
  x0_hat = pc.x0_from_velocity(x_sigma, sigma, f)
  # c_skip * x_sigma and c_out * F cancel to O(1): error ~ a few ulp(5) ~ 1e-6.
  np.testing.assert_allclose(x0_hat, x0, atol=5e-6)
  # The inverse divides by t, so errors grow to ~ulp(5) / t(0.002) ~ 2e-4 at the bottom.
  np.testing.assert_allclose(pc.velocity_from_x0(x_sigma, sigma, x0_hat), f, atol=5e-4)


def test_eps_from_x0_recovers_noise():
  x0, eps = _latent(4), _latent(5)
  sigma = jnp.asarray(SIGMAS)
  x_sigma = pc.add_noise(x0, sigma, eps)
  # (x_sigma - x0) / sigma: cancellation error ~ulp(|x0| ~ 4) / 0.002 ~ 2e-4 at the bottom.
  np.testing.assert_allclose(pc.eps_from_x0(x_sigma, x0, sigma), eps, atol=5e-4)


def test_jit_and_float32():
  x0, eps = _latent(6), _latent(7)
  sigma = jnp.asarray(SIGMAS)
  fn = jax.jit(lambda a, s, e: pc.x0_from_velocity(pc.add_noise(a, s, e), s, e - a))
  out = fn(x0, sigma, eps)
  assert out.dtype == jnp.float32 and out.shape == x0.shape


def test_bad_shapes_raise():
  x0 = _latent(8)
  with pytest.raises(ValueError, match=r"\[B, T, H, W, C\]"):
    pc.add_noise(x0[0], jnp.ones(2), x0[0])
  with pytest.raises(ValueError, match="one noise level per sample"):
    pc.add_noise(x0, jnp.ones((x0.shape[0], 2)), x0)
  with pytest.raises(ValueError, match="eps shape"):
    pc.add_noise(x0, jnp.asarray(SIGMAS), x0[:, :1])
