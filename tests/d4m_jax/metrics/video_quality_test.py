"""video_metrics: per-frame averaging, the PSNR cap, skipped frames and metrics."""

import numpy as np
import pytest

from d4m_jax.metrics import video_quality as vq


def test_identical_and_known_error_videos():
  rng = np.random.default_rng(0)
  gt = rng.integers(20, 230, (2, 5, 32, 32, 3)).astype(np.uint8)
  same = vq.video_metrics(gt, gt, compute_fvd=False)
  # Identical frames have infinite PSNR; the cap keeps the mean finite and says so.
  assert same["psnr"] == vq.PSNR_CAP and same["ssim"] == pytest.approx(1.0, abs=1e-6)
  assert same["lpips"] == pytest.approx(0.0, abs=1e-6) and same["fvd"] is None
  assert "fvd" in same["skipped"] and same["num_videos"] == 2 and same["num_frames"] == 5
  # Frame 0 copied (a conditioning frame), later frames off by +-4: MSE 16 -> 36.09 dB, but
  # only once the copied frame is skipped.
  sign = np.where(np.indices((32, 32)).sum(0) % 2 == 0, 4, -4)[..., None]
  pred = gt.astype(np.int32)
  pred[:, 1:] += sign
  pred = pred.astype(np.uint8)
  m = vq.video_metrics(gt, pred, skip_frames=1, compute_fvd=False, compute_lpips=False)
  assert m["psnr"] == pytest.approx(10 * np.log10(255.0**2 / 16.0), rel=1e-5)
  assert m["lpips"] is None and 0.5 < m["ssim"] < 1.0
  with pytest.raises(ValueError, match="skip_frames"):
    vq.video_metrics(gt, gt, skip_frames=5, compute_fvd=False)
  with pytest.raises(ValueError, match="uint8"):
    vq.video_metrics(gt.astype(np.float32), gt.astype(np.float32))


def test_small_or_short_videos_skip_what_they_cannot_support():
  gt = np.zeros((1, 5, 16, 16, 3), np.uint8)
  m = vq.video_metrics(gt, gt)  # 16 px: no LPIPS; 5 frames: no FVD
  assert m["lpips"] is None and m["fvd"] is None and m["ssim"] is not None
  assert set(m["skipped"]) == {"lpips", "fvd"}
