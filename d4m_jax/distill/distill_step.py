"""One jitted, sharded latent-adversarial-distillation step (the paper's method).

Per iteration, on a batch of clean latents x0 with text and Video2World conditioning frames:

1. sigma_t from the discrete few-step set (eq. gen-sigma, ``few_step.draw_generator_sigma``),
   ``x_t = x0 + sigma_t eps``, generator prediction ``x_hat = denoise(G, x_t, sigma_t, cond)``.
2. One sigma' (log sigma' ~ N(0, 1)) and one eps' per sample re-noise both latents,
   ``x' = x0 + sigma' eps'`` and ``x_hat' = x_hat + sigma' eps'`` (the same noise for real and
   fake, FastGen's ``gan_use_same_t_noise``, so D compares content, not noise draws).
3. Generator loss ``L_G = lambda L_adv + L_rec`` with ``L_adv = -D(x_hat')`` and
   ``L_rec = w(sigma_t) ||x_hat - x0||^2``, ``w = (1 + sigma)^2 / sigma^2``, plus, in the same
   iteration, the domain-adaptation reconstruction loss at log sigma ~ N(0, 1)
   (``world_model_loss``).
4. Discriminator hinge loss ``ReLU(1 - D(x')) + ReLU(1 + D(x_hat'))`` on the heads only, judged
   against the pre-update generator (simultaneous updates, as in ADD).

Separate optimizers for G and the heads; the power EMA of G follows each G update. The frozen
teacher is an input that is neither differentiated nor returned.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from d4m_jax import diffusion
from d4m_jax import sharding as shd
from d4m_jax.distill import adversarial_losses as adv
from d4m_jax.distill import discriminator as disc
from d4m_jax.distill.distill_state import DistillState
from d4m_jax.training import optimizer as optim_lib
from d4m_jax.training import train_step as step_lib
from d4m_jax.training import world_model_loss as wml


@dataclasses.dataclass(frozen=True)
class DistillConfig:
  """Objective of the distillation step.

  Attributes:
    schedule: the generator's discrete sigma levels (T_g = 8, exponent p).
    generator_sigma_probs: optional probabilities of levels t = 1..T_g (uniform when None).
    adv_weight: lambda of ``L_G = lambda L_adv + L_rec`` (paper: 0.1).
    rec_weight: weight of L_rec (paper: 1).
    rec_loss_scale: multiplier inside L_rec; 1 is the paper's eq. recon (upstream Cosmos
      training uses 10).
    da_weight: weight of the domain-adaptation reconstruction term (0 disables it).
    da_loss: settings of that term (log-normal sigma law by default).
    min_condition_frames: fewest conditioning latent frames per sample.
    max_condition_frames: most conditioning latent frames per sample.
  """

  schedule: diffusion.FewStepSchedule = diffusion.FewStepSchedule()
  generator_sigma_probs: tuple[float, ...] | None = None
  adv_weight: float = 0.1
  rec_weight: float = 1.0
  rec_loss_scale: float = 1.0
  da_weight: float = 1.0
  da_loss: wml.WorldModelLossConfig = wml.WorldModelLossConfig(loss_scale=1.0)
  min_condition_frames: int = 1
  max_condition_frames: int = 2


def discriminator_objective(
  heads_graphdef, d_params, real_feats: Sequence[jax.Array], fake_feats: Sequence[jax.Array],
  frame_weights: jax.Array | None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
  """The heads' hinge loss on teacher features; features are constants (``stop_gradient``).

  Returns:
    ``(loss, metrics)`` with the real / fake hinge parts and the accuracy metrics.
  """
  real_feats = jax.lax.stop_gradient(list(real_feats))
  fake_feats = jax.lax.stop_gradient(list(fake_feats))
  real = disc.head_logits(heads_graphdef, d_params, real_feats)
  fake = disc.head_logits(heads_graphdef, d_params, fake_feats)
  loss, parts = adv.hinge_discriminator_loss(real, fake, frame_weights)
  metrics = {"hinge_real": parts["real"], "hinge_fake": parts["fake"]}
  metrics.update(adv.discriminator_accuracy(real, fake, frame_weights))
  return loss, metrics


def make_distill_step(
  graphdef,
  heads_graphdef,
  feature_indices: Sequence[int],
  cfg: DistillConfig,
  g_optimizer: optax.GradientTransformation,
  d_optimizer: optax.GradientTransformation,
  ema_gamma: float | None,
) -> Callable[[DistillState, Any, Mapping[str, jax.Array], jax.Array], tuple[DistillState, dict]]:
  """Builds the pure step ``(state, teacher_params, batch, rng) -> (state, metrics)``.

  Args:
    graphdef: DiT graph definition, shared by teacher and student (same architecture).
    heads_graphdef: graph definition of the ``DiscriminatorHeads``.
    feature_indices: teacher blocks feeding the heads (the heads' ``indices``).
    cfg: the objective.
    g_optimizer, d_optimizer: the two optimizers (``optimizer.make_optimizer``).
    ema_gamma: power-EMA exponent of G, or None without EMA.

  Returns:
    The step; its key is ``fold_in(rng, state.step)`` (resumption reproduces the noise).
    Metrics: ``distill/*`` loss terms and sigma statistics, ``d/*`` accuracy and logits,
    ``g/grad_norm``, ``d/grad_norm`` (pre-clip) and learning rates.
  """
  indices = tuple(feature_indices)

  def step(state: DistillState, teacher_params, batch, rng):
    wml.check_batch(batch)
    k_sig, k_eps, k_cond, k_dsig, k_deps, k_da = jax.random.split(
      jax.random.fold_in(rng, state.step), 6)
    latent_axes = (shd.BATCH, shd.TIME)
    x0 = shd.constrain(batch["latent"].astype(jnp.float32), latent_axes)
    text = batch["text"]
    b, t = x0.shape[:2]
    condition, weights = None, None
    if t > 1 and cfg.max_condition_frames > 0:
      condition = diffusion.draw_condition(
        k_cond, x0, min_frames=cfg.min_condition_frames, max_frames=cfg.max_condition_frames)
      weights = 1.0 - condition.mask  # conditioning frames are equal in x' and x_hat'
    sigma_t, level = diffusion.draw_generator_sigma(
      k_sig, b, cfg.schedule, cfg.generator_sigma_probs)
    eps = shd.constrain(diffusion.standard_normal(k_eps, x0.shape), latent_axes)
    x_t = diffusion.add_noise(x0, sigma_t, eps)
    sigma_d = diffusion.draw_discriminator_sigma(k_dsig, b)
    eps_d = shd.constrain(diffusion.standard_normal(k_deps, x0.shape), latent_axes)
    features = functools.partial(disc.teacher_features, graphdef, teacher_params,
                                 sigma=sigma_d, text=text, condition=condition, indices=indices)
    with jax.named_scope("real_features"):
      real_feats = features(diffusion.add_noise(x0, sigma_d, eps_d))

    def g_objective(g_params):
      x0_hat = diffusion.denoise(wml.make_net_fn(graphdef, g_params, text), x_t, sigma_t,
                                 condition).x0
      l_rec, _ = diffusion.reconstruction_loss(x0, x0_hat, sigma_t,
                                               loss_scale=cfg.rec_loss_scale)
      fake_feats = features(diffusion.add_noise(x0_hat, sigma_d, eps_d))
      l_adv = adv.hinge_generator_loss(
        disc.head_logits(heads_graphdef, state.d_params, fake_feats), weights)
      total = cfg.adv_weight * l_adv + cfg.rec_weight * l_rec
      aux = {"distill/g_adv": l_adv, "distill/g_rec": l_rec,
             "distill/x0_mse": jnp.mean(jnp.square(x0_hat - x0))}
      if cfg.da_weight:
        l_da, da_metrics = wml.world_model_loss(g_params, graphdef, batch, k_da, cfg.da_loss)
        total = total + cfg.da_weight * l_da
        aux["distill/da_rec"] = l_da
        aux["distill/da_x0_mse"] = da_metrics["train/x0_mse"]
      aux["distill/g_loss"] = total
      return total, (aux, fake_feats)

    with jax.named_scope("generator_loss_and_grad"):
      (_, (metrics, fake_feats)), g_grads = jax.value_and_grad(g_objective, has_aux=True)(
        state.g_params)
    with jax.named_scope("discriminator_loss_and_grad"):
      (d_loss, d_metrics), d_grads = jax.value_and_grad(discriminator_objective, argnums=1,
                                                        has_aux=True)(
        heads_graphdef, state.d_params, real_feats, fake_feats, weights)
    with jax.named_scope("optimizers"):
      g_params, g_opt_state, g_ema = step_lib.apply_update(
        g_optimizer, g_grads, state.g_opt_state, state.g_params, state.g_ema, state.step,
        ema_gamma)
      d_params, d_opt_state, _ = step_lib.apply_update(
        d_optimizer, d_grads, state.d_opt_state, state.d_params)
    metrics = dict(metrics)
    metrics["distill/d_loss"] = d_loss
    metrics.update({f"d/{k}": v for k, v in d_metrics.items()})
    metrics.update(optim_lib.optimizer_metrics(g_opt_state, prefix="g/"))
    metrics.update(optim_lib.optimizer_metrics(d_opt_state, prefix="d/"))
    metrics["g/param_norm"] = step_lib.global_norm(g_params)
    metrics["distill/log_sigma_t"] = jnp.mean(jnp.log(sigma_t))
    metrics["distill/level_mean"] = jnp.mean(level.astype(jnp.float32))
    # The trainer's NaN guard reads train/loss; here it is the generator objective.
    metrics["train/loss"] = metrics["distill/g_loss"]
    metrics["train/param_norm"] = metrics["g/param_norm"]
    new_state = DistillState(step=state.step + 1, g_params=g_params, g_opt_state=g_opt_state,
                             g_ema=g_ema, d_params=d_params, d_opt_state=d_opt_state)
    return new_state, metrics

  return step


def jit_distill_step(
  step_fn,
  state_shardings: DistillState,
  teacher_shardings,
  batch_shardings: Mapping[str, NamedSharding],
  mesh: Mesh,
  rules: shd.Rules,
):
  """``jax.jit`` of the step with explicit shardings; the state (only) is donated.

  Returns:
    ``(state, teacher_params, batch, rng) -> (state, metrics)``; callers must drop their
    reference to the donated input state. The teacher is read, never written.
  """
  replicated = NamedSharding(mesh, PartitionSpec())

  @functools.wraps(step_fn)
  def with_rules(state, teacher_params, batch, rng):
    with shd.use_mesh(mesh, rules):
      return step_fn(state, teacher_params, batch, rng)

  return jax.jit(
    with_rules,
    in_shardings=(state_shardings, teacher_shardings, dict(batch_shardings), replicated),
    out_shardings=(state_shardings, replicated),
    donate_argnums=(0,),
  )
