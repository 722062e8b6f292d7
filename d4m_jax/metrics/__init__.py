"""Video-quality metrics: PSNR and SSIM (``image_quality``); LPIPS and FVD live beside them."""
