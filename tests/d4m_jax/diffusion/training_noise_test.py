"""Statistics of the training sigma draws (cosmos_dit.md section 6; the paper's log-normals)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from d4m_jax.diffusion import preconditioning as pc
from d4m_jax.diffusion import training_noise as tn

N = 100_000
# Sampling error of a N(0, 1) sample median: sqrt(pi / 2) / sqrt(N) ~ 0.004; of the std: ~0.0022.
MEDIAN_TOL = 5 * math.sqrt(math.pi / 2 / N)
STD_TOL = 5 / math.sqrt(2 * N)


def _log(x):
  return np.log(np.asarray(x, np.float64))


def test_video_log_normal_times_sqrt_t():
  cfg = tn.CosmosNoiseConfig(high_sigma_ratio=0.0)
  sigma = jax.jit(tn.draw_cosmos_sigma, static_argnums=(1, 2, 3))(jax.random.key(0), N, 16, cfg)
  assert sigma.shape == (N,) and sigma.dtype == jnp.float32
  log_s = _log(sigma)
  assert abs(np.median(log_s) - math.log(4.0)) < MEDIAN_TOL  # sqrt(16) = 4
  assert abs(log_s.std() - 1.0) < STD_TOL


def test_high_sigma_branch_fraction_and_range():
  t_latent = 24  # 16 fps clips: multiplier sqrt(24)
  sigma = tn.draw_cosmos_sigma(jax.random.key(1), N, t_latent)
  log_s = _log(sigma)
  # The base branch exceeds 200 with P(z > log(200 / sqrt(24))) ~ 1e-4, so sigma >= 200 is
  # essentially the high branch: fraction 0.05 (+1e-4), Binomial sd sqrt(.05 .95 / N) ~ 7e-4.
  high = sigma >= 200.0
  assert abs(high.mean() - 0.05) < 5 * math.sqrt(0.05 * 0.95 / N) + 1e-4
  lo, hi = math.log(200.0), math.log(1e5)
  assert log_s.max() <= hi + 1e-5
  # log sigma in the high branch ~ U(lo, hi): mean (lo + hi) / 2, sd (hi - lo) / sqrt(12 n).
  n_high = int(high.sum())
  assert abs(log_s[high].mean() - (lo + hi) / 2) < 5 * (hi - lo) / math.sqrt(12 * n_high)
  # The rest keeps the sqrt(T) log-normal median (the ~5 % removal is independent of it).
  assert abs(np.median(log_s[~high]) - 0.5 * math.log(t_latent)) < 1.1 * MEDIAN_TOL


def test_images_have_no_multiplier_and_no_high_branch():
  sigma = tn.draw_cosmos_sigma(jax.random.key(2), N, 1)
  log_s = _log(sigma)
  assert abs(np.median(log_s)) < MEDIAN_TOL
  # P(sigma >= 200) = P(z > 5.3) ~ 6e-8 under the plain log-normal.
  assert np.all(np.asarray(sigma) < 200.0)


def test_explicit_multiplier_and_mean():
  cfg = tn.CosmosNoiseConfig(p_mean=math.log(4.0), video_noise_multiplier=2.0, high_sigma_ratio=0.0)
  log_s = _log(tn.draw_cosmos_sigma(jax.random.key(3), N, 8, cfg))
  assert abs(np.median(log_s) - math.log(8.0)) < MEDIAN_TOL


def test_paper_log_normals():
  for draw in (tn.draw_log_normal_sigma, tn.draw_discriminator_sigma):
    log_s = _log(jax.jit(draw, static_argnums=1)(jax.random.key(4), N))
    assert abs(log_s.mean()) < 5 / math.sqrt(N)
    assert abs(log_s.std() - 1.0) < STD_TOL


def test_draw_noisy_latent():
  x0 = pc.standard_normal(jax.random.key(5), (3, 2, 4, 4, 16))
  sigma = jnp.array([0.1, 1.0, 10.0])
  x_sigma, eps = tn.draw_noisy_latent(jax.random.key(6), x0, sigma)
  assert x_sigma.dtype == jnp.float32 and eps.shape == x0.shape
  np.testing.assert_allclose(x_sigma, x0 + sigma[:, None, None, None, None] * eps, rtol=1e-6)
  assert abs(float(eps.std()) - 1.0) < 0.05  # 1536 draws: sd of the std ~0.018


def test_config_validation():
  with pytest.raises(ValueError, match="high_sigma_ratio"):
    tn.CosmosNoiseConfig(high_sigma_ratio=1.5)
  with pytest.raises(ValueError, match="high_sigma_min < high_sigma_max"):
    tn.CosmosNoiseConfig(high_sigma_min=1e5, high_sigma_max=200.0)
