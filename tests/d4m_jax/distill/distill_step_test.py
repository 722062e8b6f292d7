"""The distillation step: frozen teacher, heads-only D updates, sharded on 8 fake devices."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from d4m_jax import diffusion
from d4m_jax import sharding as shd
from d4m_jax.data import synthetic
from d4m_jax.distill import discriminator as disc
from d4m_jax.distill import distill_state as dst
from d4m_jax.distill import distill_step as dstep
from d4m_jax.models import dit, dit_config
from d4m_jax.training import ema as ema_lib
from d4m_jax.training import optimizer as optim_lib
from d4m_jax.training import train_step as step_lib
from d4m_jax.training import trainer

G_LR, D_LR, STEPS = 1e-4, 1e-3, 4
BATCH_LOGICAL = {"latent": (shd.BATCH, shd.TIME), "text": (shd.BATCH,)}


def _data(batch_size=8):
  return synthetic.SyntheticLatentVideos(batch_size=batch_size, frames=4, height=8, width=8,
                                         text_tokens=8, text_dim=32)


def _heads(cfg, dcfg):
  heads_fn = lambda r: disc.make_heads(cfg, dcfg, r)
  graphdef, _ = nnx.split(nnx.eval_shape(lambda: heads_fn(nnx.Rngs(0))))
  return heads_fn, graphdef


@pytest.fixture(scope="module")
def setup():
  cfg = dit_config.tiny_config(dtype="float32")
  graphdef, abstract = dit.init_abstract(cfg)
  teacher = nnx.state(dit.DiT(cfg, rngs=nnx.Rngs(0)), nnx.Param)
  dcfg = disc.DiscriminatorConfig(hidden_channels=16)
  heads_fn, heads_graphdef = _heads(cfg, dcfg)
  return cfg, graphdef, abstract, teacher, dcfg, heads_fn, heads_graphdef


def test_default_feature_blocks_and_validation():
  dcfg = disc.DiscriminatorConfig()
  assert dcfg.resolve_indices(28) == (13, 20, 27)  # FastGen's Cosmos-2B placement
  assert dcfg.resolve_indices(2) == (0, 1)
  assert disc.DiscriminatorConfig(feature_indices=(3, 1, 3)).resolve_indices(4) == (1, 3)
  with pytest.raises(ValueError, match=r"outside \[0, 4\)"):
    disc.DiscriminatorConfig(feature_indices=(4,)).resolve_indices(4)
  with pytest.raises(ValueError, match="multiple of num_groups"):
    disc.DiscriminatorConfig(hidden_channels=12, num_groups=8)


@pytest.mark.slow  # a DiT backward compile: ~20 s warm, up to ~4 min cold on a busy 2-core CPU
def test_teacher_features_pass_gradients_to_input_not_to_teacher(setup):
  cfg, graphdef, _, teacher, dcfg, heads_fn, heads_graphdef = setup
  batch = _data(2).batch(0)
  x0, text = jnp.asarray(batch["latent"]), jnp.asarray(batch["text"])
  sigma = jnp.asarray([0.5, 2.0])
  cond = diffusion.make_condition(x0, 1)
  heads = nnx.state(heads_fn(nnx.Rngs(1)), nnx.Param)

  def score(teacher_params, x):
    feats = disc.teacher_features(graphdef, teacher_params, x, sigma, text, cond, (0, 1))
    return sum(jnp.sum(l) for l in disc.head_logits(heads_graphdef, heads, feats))

  x_noisy = x0 + sigma[:, None, None, None, None]
  g_teacher, g_x = jax.jit(jax.grad(score, argnums=(0, 1)))(teacher, x_noisy)
  # stop_gradient on the teacher: exactly zero, every leaf.
  assert all(float(jnp.max(jnp.abs(g))) == 0.0 for g in jax.tree.leaves(g_teacher))
  # The generator's adversarial signal flows through the frozen net into its input, except on
  # the conditioning frame, which denoise replaces with the ground truth.
  g_x = np.asarray(g_x)
  assert np.abs(g_x[:, 1:]).max() > 0 and np.abs(g_x[:, 0]).max() == 0
  feats = disc.teacher_features(graphdef, teacher, x0, sigma, text, cond, (1, 0))
  assert [f.shape for f in feats] == [(2, 4, 4, 4, cfg.model_channels)] * 2  # token grids
  logits = disc.head_logits(heads_graphdef, heads, feats[::-1])
  assert [l.shape for l in logits] == [(2, 4, 4, 4)] * 2  # one score per latent token position


def test_discriminator_objective_trains_heads_only(setup):
  _, _, _, _, dcfg, heads_fn, heads_graphdef = setup
  rng = np.random.default_rng(0)
  real = [jnp.asarray(rng.normal(size=(2, 3, 4, 4, 64)), jnp.float32) for _ in range(2)]
  fake = [jnp.asarray(rng.normal(size=(2, 3, 4, 4, 64)), jnp.float32) for _ in range(2)]
  heads = nnx.state(heads_fn(nnx.Rngs(1)), nnx.Param)
  w = jnp.asarray([[0.0, 1.0, 1.0]] * 2)
  objective = lambda d, r, f: dstep.discriminator_objective(heads_graphdef, d, r, f, w)[0]
  grads = jax.jit(jax.grad(objective, argnums=(0, 1, 2)))(heads, real, fake)
  g_heads, g_real, g_fake = grads
  # Features (hence teacher and generator) receive nothing from the D loss ...
  assert all(float(jnp.max(jnp.abs(g))) == 0.0 for g in jax.tree.leaves((g_real, g_fake)))
  # ... and every head parameter receives something.
  assert all(float(jnp.max(jnp.abs(g))) > 0.0 for g in jax.tree.leaves(g_heads))


def test_generator_sigma_is_drawn_from_eq_gen_sigma():
  cfg = dstep.DistillConfig()
  t_g, p, lo, hi = 8, 7.0, 0.002, 80.0
  expected = [(lo ** (1 / p) + t / t_g * (hi ** (1 / p) - lo ** (1 / p))) ** p
              for t in range(1, t_g + 1)]
  np.testing.assert_allclose(cfg.schedule.sigmas(), expected, rtol=1e-12)
  sigma, level = diffusion.draw_generator_sigma(jax.random.key(0), 4096, cfg.schedule)
  # float32 copies of the float64 levels, and each sample's sigma is its level's value.
  np.testing.assert_allclose(np.asarray(sigma),
                             np.asarray(expected, np.float32)[np.asarray(level) - 1])
  assert set(np.unique(np.asarray(level)).tolist()) == set(range(1, 9))  # all levels visited


@pytest.mark.slow  # the 8-device SPMD compile: ~30 s warm, 1-7 min cold on a busy 2-core CPU
def test_sharded_steps_on_8_devices(setup):
  cfg, graphdef, abstract, teacher, dcfg, heads_fn, heads_graphdef = setup
  assert jax.device_count() == 8
  mesh = shd.make_mesh(shd.MeshConfig(fsdp=-1))  # FSDP over all 8
  rules = shd.DEFAULT_RULES
  t_sh = dst.teacher_sharding(abstract, mesh, rules)
  teacher = jax.device_put(teacher, t_sh)
  teacher_before = jax.device_get(teacher)
  gtx = optim_lib.make_optimizer(optim_lib.OptimConfig(lr=G_LR, schedule="constant",
                                                       weight_decay=0.0))
  dtx = optim_lib.make_optimizer(optim_lib.OptimConfig(lr=D_LR, schedule="constant"))
  init = dst.make_init_fn(heads_fn, gtx, dtx, use_ema=True)
  state, shardings, _ = dst.create_distill_state(init, teacher, t_sh, gtx, dtx,
                                                 jax.random.key(1), mesh, rules)
  g0, d0 = jax.device_get(state.g_params), jax.device_get(state.d_params)
  kernel = state.g_params["blocks"]["mlp"]["layer1"]["kernel"]
  assert "fsdp" in str(kernel.sharding.spec)  # the generator really is FSDP-sharded
  jax.tree.map(lambda a, b: np.testing.assert_array_equal(a, b), g0, teacher_before)
  indices = dcfg.resolve_indices(cfg.num_blocks)
  step = dstep.make_distill_step(graphdef, heads_graphdef, indices, dstep.DistillConfig(), gtx,
                                 dtx, ema_lib.ema_gamma(0.1))
  data = _data()
  b_sh = step_lib.batch_sharding(BATCH_LOGICAL, mesh, rules,
                                 {k: v.shape for k, v in data.batch(0).items()})
  jitted = dstep.jit_distill_step(step, shardings, t_sh, b_sh, mesh, rules)
  history = []
  for i in range(STEPS):
    state, metrics = jitted(state, teacher, trainer.to_global(data.batch(i), b_sh),
                            jax.random.key(0))
    history.append({k: float(v) for k, v in jax.device_get(metrics).items()})
  for m in history:
    bad = [k for k, v in m.items() if not np.isfinite(v)]
    assert not bad, f"non-finite metrics {bad}"
    for k in ("distill/g_adv", "distill/g_rec", "distill/da_rec", "distill/d_loss", "d/acc",
              "d/acc_real", "d/acc_fake", "g/grad_norm", "d/grad_norm"):
      assert k in m
    assert 1.0 <= m["distill/level_mean"] <= 8.0
  assert int(state.step) == STEPS
  # The frozen teacher is bit-identical after the steps (it is read, never written or donated).
  jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), b),
               jax.device_get(teacher), teacher_before)
  # Both players moved. Adam moves an element by at most ~lr per step (clipped, no decay here).
  g_delta = max(float(np.max(np.abs(np.asarray(a) - b)))
                for a, b in zip(jax.tree.leaves(jax.device_get(state.g_params)),
                                jax.tree.leaves(g0)))
  assert 0.0 < g_delta <= 1.5 * G_LR * STEPS
  d_delta = [float(np.max(np.abs(np.asarray(a) - b)))
             for a, b in zip(jax.tree.leaves(jax.device_get(state.d_params)), jax.tree.leaves(d0))]
  assert all(v > 0 for v in d_delta)
  # The heads learn fast on a fixed teacher: the hinge loss falls and D beats chance.
  assert history[-1]["distill/d_loss"] < history[0]["distill/d_loss"]
  assert history[-1]["d/acc"] > 0.5
  # The EMA trails the generator: it moved less from the start than the generator did.
  e = jax.device_get(state.g_ema["blocks"]["mlp"]["layer1"]["kernel"])
  g = jax.device_get(state.g_params["blocks"]["mlp"]["layer1"]["kernel"])
  start = g0["blocks"]["mlp"]["layer1"]["kernel"]
  assert 0 < np.abs(e - start).max() <= np.abs(g - start).max()
