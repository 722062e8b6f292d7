"""Tests of the reconstruction loss and its velocity form (cosmos_dit.md section 6)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from d4m_jax.diffusion import conditioning as cl
from d4m_jax.diffusion import losses
from d4m_jax.diffusion import preconditioning as pc

B, T, H, W, C = 6, 4, 2, 2, 16


def _normal(seed, shape=(B, T, H, W, C)):
  return pc.standard_normal(jax.random.key(seed), shape)


def _random_net(net_input, timesteps, condition_mask):
  # Any smooth function of all three inputs; it is not the true velocity.
  return jnp.tanh(net_input) * (1 + timesteps[:, :, None, None, None]) - 0.3


def test_x0_form_equals_velocity_form():
  x0, eps = _normal(0), _normal(1)
  sigma = jnp.array([0.01, 0.3, 1.0, 5.0, 80.0, 2000.0], jnp.float32)
  cond = cl.make_condition(x0, jnp.array([1, 2, 0, 1, 2, 1]))
  loss, aux = losses.denoising_loss(_random_net, x0, sigma, eps, cond)
  v_loss, v_per = losses.velocity_loss(aux["net_out"], x0, eps, cond.mask)
  # w (x0 - x0_pred)^2 with w = 1/t^2 magnifies float32 rounding of x0_pred by 1/t:
  # at sigma = 0.01 the residual is ~1e-2 * O(1), rounded to ~1e-7 -> relative ~1e-5.
  np.testing.assert_allclose(aux["per_sample"], v_per, rtol=1e-4)
  np.testing.assert_allclose(loss, v_loss, rtol=1e-4)
  np.testing.assert_allclose(loss, aux["per_sample"].mean(), rtol=1e-6)


def test_condition_frames_zero_error_but_counted():
  x0 = _normal(2)
  sigma = jnp.full((B,), 1.0)  # w = 4
  n_cond = jnp.array([0, 1, 2, 3, 1, 2])
  cond = cl.make_condition(x0, n_cond)
  # An x0 estimate off by exactly 0.5 everywhere except on the conditioning frames.
  x0_pred = cl.pin_condition(x0 + 0.5, cond)
  loss, per = losses.reconstruction_loss(x0, x0_pred, sigma)
  expected = 10.0 * 4.0 * 0.25 * (T - np.asarray(n_cond)) / T  # denominator keeps all T frames
  np.testing.assert_allclose(per, expected, rtol=1e-6)
  np.testing.assert_allclose(loss, expected.mean(), rtol=1e-6)
  # The velocity form with F off by 0.5 / t on free frames gives the same numbers.
  eps = _normal(3)
  f = pc.velocity_target(x0, eps) + 0.5 / 0.5
  _, v_per = losses.velocity_loss(f, x0, eps, cond.mask)
  np.testing.assert_allclose(v_per, expected, rtol=1e-5)


def test_oracle_net_has_zero_loss_and_zero_net_is_target_mse():
  x0, eps = _normal(4), _normal(5)
  sigma = jnp.geomspace(0.05, 50.0, B).astype(jnp.float32)
  cond = cl.make_condition(x0, 1)
  oracle = lambda *_: eps - x0
  loss, _ = losses.denoising_loss(oracle, x0, sigma, eps, cond)
  # Float32 cancellation (~1e-6) times 1/t (<= 21) squared, times 10: well below 1e-6.
  assert float(loss) < 1e-6
  zero_loss, aux = losses.denoising_loss(lambda a, *_: jnp.zeros_like(a), x0, sigma, eps, cond)
  target = np.asarray(eps - x0)[:, 1:]  # frame 0 is conditioning
  expected = 10.0 * (target**2).sum(axis=(1, 2, 3, 4)) / (T * H * W * C)
  np.testing.assert_allclose(aux["per_sample"], expected, rtol=1e-4)


def test_weight_and_jit_grad():
  np.testing.assert_allclose(losses.sigma_loss_weight(jnp.array([1.0, 0.5])), [4.0, 9.0])
  x0, eps = _normal(6), _normal(7)
  sigma = jnp.full((B,), 2.0)

  def loss_of(scale):
    net = lambda a, t, m: scale * a
    return losses.denoising_loss(net, x0, sigma, eps)[0]

  val, grad = jax.jit(jax.value_and_grad(loss_of))(jnp.float32(0.7))
  assert val.dtype == jnp.float32 and np.isfinite(float(grad))
  # Central difference in float32 on a quadratic in `scale`: exact up to rounding (~1e-3 rel).
  fd = (loss_of(0.7 + 1e-2) - loss_of(0.7 - 1e-2)) / 2e-2
  np.testing.assert_allclose(grad, fd, rtol=2e-3)


def test_shape_errors():
  x0 = _normal(8)
  with pytest.raises(ValueError, match="x0_pred shape"):
    losses.reconstruction_loss(x0, x0[:, :2], jnp.ones(B))
  with pytest.raises(ValueError, match="condition_mask shape"):
    losses.velocity_loss(x0, x0, x0, jnp.ones((B, T + 1)))
