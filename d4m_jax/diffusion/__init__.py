"""Diffusion math of the Cosmos-Predict2 world model and its few-step distillation.

Modules:
  preconditioning  rectified flow in EDM form (c_skip, c_out, c_in, c_noise), noising.
  conditioning     Video2World frame conditioning, ``denoise``, text dropout, guidance.
  training_noise   Cosmos training sigma law; the paper's log-normal DA / discriminator sigma.
  losses           sigma-weighted x0 reconstruction loss and its velocity form.
  ab2_sampler      35-step Karras + Adams-Bashforth teacher sampler.
  few_step         eq. gen-sigma levels, generator sigma draws, few-step sampler.

Nothing here imports the network: it is passed in as a ``NetFn``.
"""

from d4m_jax.diffusion.ab2_sampler import (
  KarrasSchedule,
  StepCoefficients,
  Trajectory,
  ab2_coefficients,
  karras_sigmas,
  sample_ab2,
)
from d4m_jax.diffusion.conditioning import (
  SIGMA_CONDITIONAL,
  TEXT_DROPOUT_RATE,
  DenoiseOutput,
  NetFn,
  VideoCondition,
  X0Fn,
  denoise,
  draw_condition,
  drop_text_embeddings,
  guided_x0_fn,
  make_condition,
  make_x0_fn,
  pin_condition,
  text_keep_mask,
)
from d4m_jax.diffusion.few_step import (
  FewStepSchedule,
  draw_generator_sigma,
  few_step_levels,
  few_step_sigmas,
  sample_few_step,
)
from d4m_jax.diffusion.losses import (
  LOSS_SCALE,
  denoising_loss,
  reconstruction_loss,
  sigma_loss_weight,
  velocity_loss,
)
from d4m_jax.diffusion.preconditioning import (
  Preconditioning,
  add_noise,
  eps_from_x0,
  expand_sigma,
  rf_preconditioning,
  sigma_to_t,
  standard_normal,
  t_to_sigma,
  velocity_from_x0,
  velocity_target,
  x0_from_velocity,
)
from d4m_jax.diffusion.training_noise import (
  CosmosNoiseConfig,
  draw_cosmos_sigma,
  draw_discriminator_sigma,
  draw_log_normal_sigma,
  draw_noisy_latent,
)
