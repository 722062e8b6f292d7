"""Structure, shapes, masking and input checks of the ACT-style action model (tiny preset)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from d4m_jax.act import config as act_config
from d4m_jax.act import losses, model, vision
from d4m_jax.act.train import example_batch

TINY = act_config.get_config("tiny")
# XLA-CPU compiles the initialiser of ~100 parameters several times faster with the RBG
# generator than with threefry (no unrolled hash per draw); the model does not depend on it.
KEY = jax.random.key(0, impl="unsafe_rbg")


def _expected_params(cfg: act_config.ActConfig) -> int:
  """Parameter count from the architecture description, written independently of the code."""
  d, f, a, p = cfg.dim_model, cfg.dim_feedforward, cfg.action_dim, cfg.proprio_dim

  def resnet():
    ch = cfg.vision_channels
    n = 7 * 7 * 3 * ch[0] + 2 * ch[0]
    cin = ch[0]
    for i, cout in enumerate(ch):
      for j in range(cfg.vision_blocks):
        n += 9 * cin * cout + 9 * cout * cout + 4 * cout
        if (i > 0 and j == 0) or cin != cout:
          n += cin * cout + 2 * cout
        cin = cout
    return n + cin * d + d  # 1x1 projection

  mha = 4 * (d * d + d)
  ff = d * f + f + f * d + d
  enc_layer, dec_layer = mha + ff + 4 * d, 2 * mha + ff + 6 * d
  final_enc_norm = 2 * d if cfg.pre_norm else 0
  text_tokens = 1 if cfg.text_tokens == "pooled" else cfg.max_text_tokens
  n = resnet() * (2 if cfg.use_imagination else 1)
  n += (cfg.latent_dim + 1) * d + (p + 1) * d + (cfg.text_dim + 1) * d
  n += (2 + text_tokens + cfg.num_frames + len(cfg.cameras) + cfg.chunk_size) * d
  n += cfg.num_imagined * d if cfg.use_imagination else 0
  n += cfg.num_encoder_layers * enc_layer + final_enc_norm
  n += cfg.num_decoder_layers * dec_layer + 2 * d + d * a + a
  if cfg.use_vae:
    n += d + (p + 1) * d + (a + 1) * d + cfg.num_vae_layers * enc_layer + final_enc_norm
    n += d * 2 * cfg.latent_dim + 2 * cfg.latent_dim
  return n


@pytest.mark.parametrize("preset", ["tiny", "small", "act_base"])
def test_presets_abstract_shapes_and_param_count(preset):
  cfg = act_config.get_config(preset)
  graphdef, abstract = model.init_abstract(cfg)  # no allocation, even for act_base
  assert model.count_params(abstract) == _expected_params(cfg)
  assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(abstract))
  batch = example_batch(cfg, 2, train=True)
  out = jax.eval_shape(lambda p, b: model.apply(graphdef, p, b, rng=jax.random.key(0)),
                       abstract, batch)
  assert out.actions.shape == (2, cfg.chunk_size, cfg.action_dim)
  assert out.actions.dtype == jnp.float32
  assert out.mu.shape == out.logvar.shape == (2, cfg.latent_dim)


def test_sequence_length_of_act_base():
  # 2 (z, proprio) + 1 pooled text + 9 frames x 2 cameras x 4^2 + 93 keyframes x 2^2.
  m = jax.eval_shape(lambda: model.ActionModel(act_config.get_config("act_base"),
                                               rngs=nnx.Rngs(0)))
  assert m.num_tokens == 3 + 9 * 2 * 16 + 93 * 4


def test_sine_position_2d_matches_detr_definition():
  h, w, dim = 3, 5, 8
  pos = np.asarray(vision.sine_position_2d(h, w, dim)).reshape(h, w, dim)
  half, scale = dim // 2, 2 * np.pi
  for i in range(h):
    for j in range(w):
      y, x = (i + 1) / (h + 1e-6) * scale, (j + 1) / (w + 1e-6) * scale
      freq = 10000.0 ** (2 * (np.arange(half) // 2) / half)
      want = [np.sin(v / fr) if c % 2 == 0 else np.cos(v / fr)
              for v in (y, x) for c, fr in enumerate(freq)]
      np.testing.assert_allclose(pos[i, j], want, atol=1e-5)  # fp32 trig


@pytest.fixture(scope="module")
def tiny_params():
  return {flags: model.init_model(dataclasses.replace(TINY, use_imagination=flags[0],
                                                      use_vae=flags[1]), KEY)
          for flags in [(True, True), (False, False)]}


@pytest.mark.parametrize("imagination,vae", [(True, True), (False, False)])
def test_tiny_forward(tiny_params, imagination, vae):
  cfg = dataclasses.replace(TINY, use_imagination=imagination, use_vae=vae)
  graphdef, params = tiny_params[(imagination, vae)]
  batch = example_batch(cfg, 2)
  fwd = jax.jit(lambda p, b, k: model.apply(graphdef, p, b, rng=k, train=True))
  out = fwd(params, batch, jax.random.key(1))
  assert out.actions.shape == (2, cfg.chunk_size, cfg.action_dim)
  assert bool(jnp.all(jnp.isfinite(out.actions)))
  assert (out.mu is None) == (not vae)
  other = dict(batch, imagined=batch["images"][:, :cfg.num_imagined, 0])  # different frames
  if not imagination:
    other = dict(batch, imagined=np.zeros((2, 3, 8, 8, 3), np.uint8))  # ignored, any shape
  moved = fwd(params, other, jax.random.key(1)).actions
  # With imagination the imagined frames must reach the output; without, they are skipped.
  # 1e-6: fp32 differences from a changed input are far larger; an ignored input gives 0.
  if imagination:
    assert float(jnp.max(jnp.abs(moved - out.actions))) > 1e-6
  else:
    np.testing.assert_array_equal(moved, out.actions)


def test_inference_is_deterministic_and_training_samples_z(tiny_params):
  graphdef, params = tiny_params[(True, True)]
  batch = example_batch(TINY, 2)
  infer = {k: v for k, v in batch.items() if k not in ("actions", "is_pad")}
  run = jax.jit(lambda b, k: model.apply(graphdef, params, b, rng=k, train=False))
  a, b = run(infer, jax.random.key(1)), run(infer, jax.random.key(2))
  assert a.mu is None
  np.testing.assert_array_equal(a.actions, b.actions)  # z = 0: no randomness at all
  # 1e-5 covers fp32 differences between the two compilations.
  predict = jax.jit(lambda b: model.predict(graphdef, params, b))
  np.testing.assert_allclose(predict(batch), a.actions, atol=1e-5)
  c, d = run(batch, jax.random.key(1)), run(batch, jax.random.key(2))
  np.testing.assert_array_equal(c.mu, d.mu)  # the posterior itself is deterministic ...
  assert float(jnp.max(jnp.abs(c.actions - d.actions))) > 1e-6  # ... its sample is not


def test_posterior_ignores_padded_actions(tiny_params):
  graphdef, params = tiny_params[(True, True)]
  batch = example_batch(TINY, 2)
  pad = batch["is_pad"]
  assert pad.any() and not pad.all()
  noisy = batch["actions"] + 100.0 * pad[..., None]
  run = jax.jit(lambda b: model.apply(graphdef, params, b, rng=jax.random.key(0)))
  ref, moved = run(batch), run(dict(batch, actions=noisy))
  # The key-padding mask hides padded steps from every CVAE query; 1e-5 is fp32 reassociation.
  np.testing.assert_allclose(moved.mu, ref.mu, atol=1e-5)
  np.testing.assert_allclose(moved.logvar, ref.logvar, atol=1e-5)
  changed = run(dict(batch, actions=batch["actions"] + 1.0 * ~pad[..., None]))
  assert float(jnp.max(jnp.abs(changed.mu - ref.mu))) > 1e-4


@pytest.mark.parametrize("mode", ["pooled", "all"])
def test_text_padding_rows_do_not_matter(tiny_params, mode):
  cfg = dataclasses.replace(TINY, use_imagination=False, use_vae=False, text_tokens=mode,
                            max_text_tokens=6)
  # The pooled model's parameters do not depend on max_text_tokens: reuse them.
  graphdef, params = (model.init_model(cfg, KEY) if mode == "all"
                      else tiny_params[(False, False)])
  batch = example_batch(cfg, 2, train=False, text_len=4)  # 2 real rows + 2 zero rows
  longer = np.concatenate([batch["text"], np.zeros((2, 3, cfg.text_dim), np.float32)], axis=1)
  run = jax.jit(lambda b: model.apply(graphdef, params, b).actions)
  ref = run(batch)
  np.testing.assert_allclose(run(dict(batch, text=longer)), ref, atol=1e-5)  # fp32 sums
  real = batch["text"].copy()
  real[:, 1] += 1.0
  assert float(jnp.max(jnp.abs(run(dict(batch, text=real)) - ref))) > 1e-5


def test_l1_ignores_padded_targets_and_kl_values():
  r = np.random.default_rng(0)
  pred = r.standard_normal((3, 5, 7)).astype(np.float32)
  target = r.standard_normal((3, 5, 7)).astype(np.float32)
  is_pad = np.zeros((3, 5), bool)
  is_pad[:, 3:] = True
  out = model.ActOutput(actions=jnp.asarray(pred))
  loss, m = losses.act_loss(out, target, is_pad, kl_weight=10.0)
  want = np.abs(pred - target)[:, :3].mean()  # valid elements only
  np.testing.assert_allclose(loss, want, rtol=1e-6)
  moved = target + 50.0 * is_pad[..., None]
  np.testing.assert_allclose(losses.act_loss(out, moved, is_pad, 10.0)[0], want, rtol=1e-6)
  assert float(m["train/kl"]) == 0.0

  zeros = jnp.zeros((3, 4))
  out = model.ActOutput(actions=jnp.asarray(target), mu=zeros, logvar=zeros)
  loss, m = losses.act_loss(out, target, is_pad, kl_weight=10.0)
  assert float(m["train/kl"]) == 0.0 and float(loss) == 0.0
  # mu = 1, logvar = 0: 0.5 per latent dim, summed over 4 dims, averaged over the batch.
  out = model.ActOutput(actions=jnp.asarray(target), mu=zeros + 1.0, logvar=zeros)
  loss, m = losses.act_loss(out, target, is_pad, kl_weight=10.0)
  np.testing.assert_allclose(m["train/kl"], 2.0, rtol=1e-6)
  np.testing.assert_allclose(loss, 20.0, rtol=1e-6)
  with pytest.raises(ValueError, match="is_pad"):
    losses.act_loss(out, target, is_pad[:, :2], 1.0)


@pytest.mark.parametrize("edit,match", [
  (lambda b: b.pop("images"), "no 'images'"),
  (lambda b: b.update(images=b["images"][:, :3]), r"images.*\[B, S, N, H, W, 3\]"),
  (lambda b: b.update(images=b["images"].astype(np.float32)), "dtype float32, expected uint8"),
  (lambda b: b.update(text=np.zeros((2, 4, 5), np.float32)), r"text.*\[B, L, Dt\] \(2, \?, 16\)"),
  (lambda b: b.update(proprio=np.zeros((2, 3), np.float32)), r"proprio.*\(\?, 8\)"),
  (lambda b: b.pop("imagined"), "no 'imagined'"),
  (lambda b: b.pop("is_pad"), "no 'is_pad'"),
  (lambda b: b.update(actions=b["actions"][:, :2]), r"actions.*\(2, 8, 7\)"),
])
def test_bad_input_raises_clear_errors(tiny_params, edit, match):
  graphdef, params = tiny_params[(True, True)]
  batch = example_batch(TINY, 2)
  edit(batch)
  with pytest.raises(ValueError, match=match):
    jax.eval_shape(lambda b: model.apply(graphdef, params, b, rng=jax.random.key(0)), batch)


def test_missing_rng_raises(tiny_params):
  graphdef, params = tiny_params[(True, True)]
  with pytest.raises(ValueError, match="rng is required"):
    jax.eval_shape(lambda b: model.apply(graphdef, params, b), example_batch(TINY, 2))


def test_bfloat16_activations_track_float32(tiny_params):
  graphdef, params = tiny_params[(False, False)]
  cfg = dataclasses.replace(TINY, use_imagination=False, use_vae=False)
  graphdef16, abstract16 = model.init_abstract(dataclasses.replace(cfg, dtype="bfloat16"))
  assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(abstract16))  # params stay fp32
  batch = example_batch(cfg, 2, train=False)
  ref = jax.jit(lambda b: model.apply(graphdef, params, b).actions)(batch)
  out = jax.jit(lambda b: model.apply(graphdef16, params, b).actions)(batch)
  assert out.dtype == jnp.float32
  # bf16 keeps 8 mantissa bits; measured max error 0.022 on outputs of max 1.6 (1.4 %).
  err = float(jnp.max(jnp.abs(out - ref)))
  assert err < 0.05 * float(jnp.max(jnp.abs(ref))), err
