"""Latent adversarial distillation of the Video2World DiT (the paper's few-step student).

Modules:
  discriminator       frozen teacher-DiT features at chosen blocks -> trainable 3D-conv heads.
  adversarial_losses  hinge losses for D and G, discriminator accuracy.
  distill_state       generator / heads / two optimizers / EMA state and its shardings.
  distill_step        the one jitted, sharded distillation step.
  distill_loop        resume / compile / step / log / NaN guard / checkpoint loop around it.
  sampling            teacher (AB2) and student (few-step) samplers over parameters.
  evaluation          the teacher-vs-student table on decoded videos (FVD, SSIM, PSNR, LPIPS).
"""
