"""PSNR and SSIM on cases with known answers (``d4m_jax.metrics.image_quality``)."""

import math

import numpy as np
import pytest

from d4m_jax.metrics import image_quality


def test_psnr_identical_is_inf_and_known_mse():
  rng = np.random.default_rng(0)
  a = rng.integers(0, 256, (2, 3, 16, 16, 3), dtype=np.uint8)
  p = np.asarray(image_quality.psnr(a, a))
  assert p.shape == (2, 3) and np.all(np.isinf(p)) and np.all(p > 0)
  b = a.astype(np.float32) + 10.0  # MSE exactly 100 on every image
  np.testing.assert_allclose(image_quality.psnr(a, b), 10 * math.log10(255**2 / 100), rtol=1e-6)
  # [-1, 1] pixels (range 2) with an error of 0.1 everywhere: 10 log10(4 / 0.01) = 26.02 dB.
  x = np.zeros((4, 4, 1), np.float32)
  assert float(image_quality.psnr(x, x + 0.1, 2.0)) == pytest.approx(26.0206, abs=1e-3)


def test_ssim_identical_is_one():
  a = np.random.default_rng(1).integers(0, 256, (3, 16, 16, 3)).astype(np.float32)
  np.testing.assert_allclose(image_quality.ssim(a, a), 1.0, atol=1e-5)


def test_ssim_of_constant_images_has_closed_form():
  # Flat images have zero (co)variance, so SSIM = (2 a b + C1) / (a^2 + b^2 + C1).
  a, b = 100.0, 140.0
  c1 = (0.01 * 255) ** 2
  x, y = np.full((12, 12, 3), a, np.float32), np.full((12, 12, 3), b, np.float32)
  want = (2 * a * b + c1) / (a * a + b * b + c1)
  assert float(image_quality.ssim(x, y)) == pytest.approx(want, rel=1e-4)


def test_ssim_falls_with_noise():
  rng = np.random.default_rng(2)
  a = rng.uniform(0, 255, (16, 16, 3)).astype(np.float32)
  noise = rng.standard_normal(a.shape).astype(np.float32)
  s = [float(image_quality.ssim(a, a + sigma * noise)) for sigma in (2.0, 10.0, 40.0)]
  assert 1.0 > s[0] > s[1] > s[2]


def test_metric_shape_errors():
  with pytest.raises(ValueError, match="shapes differ"):
    image_quality.psnr(np.zeros((4, 4, 3)), np.zeros((4, 5, 3)))
  with pytest.raises(ValueError, match="need H, W >= 11"):
    image_quality.ssim(np.zeros((8, 8, 3)), np.zeros((8, 8, 3)))
