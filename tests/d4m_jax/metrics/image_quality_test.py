"""PSNR / SSIM on cases with known answers."""

import math

import numpy as np
import pytest

from d4m_jax.metrics import image_quality as iq


def test_psnr_of_a_known_mse():
  rng = np.random.default_rng(0)
  a = rng.integers(20, 230, (2, 3, 16, 16, 3)).astype(np.float32)
  # +-5 on a checkerboard of signs: MSE is exactly 25 per image.
  sign = np.where((np.indices((16, 16)).sum(0) % 2) == 0, 1.0, -1.0)[..., None]
  b = a + 5.0 * sign
  p = np.asarray(iq.psnr(a, b, 255.0))
  assert p.shape == (2, 3)
  np.testing.assert_allclose(p, 10 * math.log10(255.0**2 / 25.0), rtol=1e-6)
  assert np.all(np.isinf(np.asarray(iq.psnr(a, a))))  # identical -> inf
  # data_range scales as expected: [0, 1] images with MSE 1e-4 -> 40 dB.
  np.testing.assert_allclose(float(iq.psnr(np.zeros((4, 4, 1)), np.full((4, 4, 1), 0.01), 1.0)),
                             40.0, rtol=1e-5)


def test_ssim_identical_and_a_fixed_shift():
  rng = np.random.default_rng(1)
  a = rng.uniform(0, 255, (2, 24, 24, 3)).astype(np.float32)
  np.testing.assert_allclose(np.asarray(iq.ssim(a, a)), 1.0, rtol=1e-6)
  # Constant images v and v + c: variances and covariance vanish, so only the luminance term
  # remains: (2 v (v + c) + C1) / (v^2 + (v + c)^2 + C1) with C1 = (0.01 * 255)^2.
  v, c, c1 = 100.0, 30.0, (0.01 * 255.0) ** 2
  x, y = np.full((16, 16, 1), v, np.float32), np.full((16, 16, 1), v + c, np.float32)
  expected = (2 * v * (v + c) + c1) / (v**2 + (v + c) ** 2 + c1)
  assert float(iq.ssim(x, y)) == pytest.approx(expected, rel=1e-5)
  # A shift of a textured image lowers SSIM below 1 but keeps it high.
  s = float(iq.ssim(a[0], np.clip(a[0] + 10, 0, 255))[()])
  assert 0.9 < s < 1.0
  with pytest.raises(ValueError, match="H, W >= 11"):
    iq.ssim(np.zeros((8, 8, 3)), np.zeros((8, 8, 3)))
