"""Tests of Video2World conditioning, ``denoise``, guidance and text dropout (spec section 8)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from d4m_jax.diffusion import conditioning as cl
from d4m_jax.diffusion import preconditioning as pc

B, T, H, W, C = 4, 5, 2, 3, 16


def _normal(seed, shape=(B, T, H, W, C)):
  return pc.standard_normal(jax.random.key(seed), shape)


def _recording_net(record):
  """A net that stores its inputs and returns a fixed, input-dependent velocity."""

  def net_fn(net_input, timesteps, condition_mask):
    record.update(net_input=net_input, timesteps=timesteps, mask=condition_mask)
    return jnp.sin(net_input) + timesteps[:, :, None, None, None]

  return net_fn


def test_make_condition_prefix_mask():
  gt = _normal(0)
  cond = cl.make_condition(gt, jnp.array([0, 1, 2, 5]))
  expected = np.array([[0] * 5, [1, 0, 0, 0, 0], [1, 1, 0, 0, 0], [1] * 5], np.float32)
  np.testing.assert_array_equal(cond.mask, expected)
  assert cond.mask.dtype == jnp.float32 and cond.num_frames.dtype == jnp.int32
  with pytest.raises(ValueError, match="num_frames"):
    cl.make_condition(gt, jnp.array([1, 2]))


def test_denoise_follows_spec_inside_denoise():
  x0, eps = _normal(1), _normal(2)
  sigma = jnp.array([0.01, 1.0, 30.0, 1e4], jnp.float32)
  x_sigma = pc.add_noise(x0, sigma, eps)
  cond = cl.make_condition(x0, jnp.array([1, 2, 1, 0]))
  rec = {}
  out = cl.denoise(_recording_net(rec), x_sigma, sigma, cond)
  m = np.asarray(cond.mask)[:, :, None, None, None]
  c_in = np.asarray(1 / (1 + sigma))[:, None, None, None, None]
  # Net input: clean ground truth on conditioning frames (bitwise), c_in x_sigma elsewhere.
  np.testing.assert_array_equal(np.where(m > 0, rec["net_input"], 0), np.where(m > 0, x0, 0))
  np.testing.assert_allclose(
    np.where(m > 0, 0, rec["net_input"]), np.where(m > 0, 0, c_in * x_sigma), rtol=1e-6
  )
  # Per-frame c_noise: 1e-4 / (1 + 1e-4) on conditioning frames, t(sigma) elsewhere.
  t = np.asarray(sigma / (1 + sigma))[:, None]
  expected_t = np.where(np.asarray(cond.mask) > 0, 1e-4 / (1 + 1e-4), np.broadcast_to(t, (B, T)))
  np.testing.assert_allclose(rec["timesteps"], expected_t, rtol=1e-6)
  np.testing.assert_array_equal(rec["mask"], cond.mask)
  # Output replacement and the eps identity.
  f = np.asarray(out.net_out)
  x0_raw = c_in * x_sigma + (-np.asarray(sigma / (1 + sigma))[:, None, None, None, None]) * f
  np.testing.assert_array_equal(np.where(m > 0, out.x0, 0), np.where(m > 0, x0, 0))
  # Raw-x0 comparison: O(1 + sigma * c_in) magnitudes, float32 (~ulp(10)).
  np.testing.assert_allclose(np.where(m > 0, 0, out.x0), np.where(m > 0, 0, x0_raw), atol=1e-5)
  np.testing.assert_allclose(out.eps, (x_sigma - out.x0) / sigma[:, None, None, None, None],
                             rtol=1e-6, atol=1e-6)
  for a in out:
    assert a.dtype == jnp.float32 and a.shape == x0.shape


def test_denoise_oracle_net_is_exact():
  x0, eps = _normal(3), _normal(4)
  sigma = jnp.array([0.002, 0.5, 4.0, 80.0], jnp.float32)
  x_sigma = pc.add_noise(x0, sigma, eps)
  cond = cl.make_condition(x0, 1)
  oracle = lambda *_: eps - x0  # the true velocity
  out = jax.jit(lambda xs, s: cl.denoise(oracle, xs, s, cond))(x_sigma, sigma)
  # Cancellation in c_skip x_sigma + c_out F: a few ulp of O(5) values.
  np.testing.assert_allclose(out.x0, x0, atol=5e-6)
  # eps on free frames: the same error divided by sigma (>= 0.002) -> ~3e-3; frames 1..T-1.
  np.testing.assert_allclose(out.eps[:, 1:], eps[:, 1:], atol=5e-3)


def test_denoise_without_condition_passes_zero_mask():
  x_sigma = _normal(5)
  rec = {}
  cl.denoise(_recording_net(rec), x_sigma, jnp.ones(B), None)
  np.testing.assert_array_equal(rec["mask"], np.zeros((B, T)))
  np.testing.assert_allclose(rec["timesteps"], np.full((B, T), 0.5))


def test_denoise_shape_errors():
  x = _normal(6)
  with pytest.raises(ValueError, match="one noise level per sample"):
    cl.denoise(lambda a, *_: a, x, jnp.ones((B, T)))
  with pytest.raises(ValueError, match="does not match"):
    cl.denoise(lambda a, *_: a, x, jnp.ones(B), cl.make_condition(x[:, :2], 1))
  with pytest.raises(ValueError, match="net_fn returned shape"):
    cl.denoise(lambda a, *_: a[..., :4], x, jnp.ones(B))


def test_draw_condition_uniform_over_one_and_two():
  n_samples = 20_000
  gt = jnp.zeros((n_samples, 3, 1, 1, 1))
  cond = jax.jit(cl.draw_condition)(jax.random.key(0), gt)
  n = np.asarray(cond.num_frames)
  assert set(np.unique(n)) == {1, 2}
  # Binomial(20000, 0.5): sd 0.0035; 5 sd.
  assert abs((n == 1).mean() - 0.5) < 5 * np.sqrt(0.25 / n_samples)
  np.testing.assert_array_equal(np.asarray(cond.mask).sum(1), n)
  # Images (T = 1) are never conditioned.
  img = cl.draw_condition(jax.random.key(1), jnp.zeros((8, 1, 2, 2, 16)))
  np.testing.assert_array_equal(img.mask, np.zeros((8, 1)))
  with pytest.raises(ValueError, match="max_frames=2 must be < T=2"):
    cl.draw_condition(jax.random.key(2), jnp.zeros((2, 2, 1, 1, 1)))


def test_pin_condition_replaces_only_condition_frames():
  x, gt = _normal(7), _normal(8)
  cond = cl.make_condition(gt, jnp.array([0, 1, 2, 1]))
  pinned = cl.pin_condition(x, cond)
  m = np.asarray(cond.mask)[:, :, None, None, None] > 0
  np.testing.assert_array_equal(pinned, np.where(m, gt, x))


def test_guidance_formula_and_skip():
  x = _normal(9)
  s = jnp.ones(B)
  cond_fn = lambda a, sg: 2.0 * a
  uncond_fn = lambda a, sg: a + 1.0
  g = cl.guided_x0_fn(cond_fn, uncond_fn, 7.0)(x, s)
  np.testing.assert_allclose(g, 2 * x + 7 * (2 * x - (x + 1)), rtol=1e-6, atol=1e-6)

  def exploding(*_):
    raise AssertionError("the unconditional pass must be skipped at g = 0")

  np.testing.assert_array_equal(cl.guided_x0_fn(cond_fn, exploding, 0.0)(x, s), 2 * x)
  with pytest.raises(ValueError, match="unconditional"):
    cl.guided_x0_fn(cond_fn, None, 4.0)


def test_text_dropout_zeroes_whole_samples():
  n_samples = 20_000
  emb = 1.0 + jax.random.uniform(jax.random.key(10), (n_samples, 7, 3))  # never zero
  out = np.asarray(jax.jit(cl.drop_text_embeddings)(jax.random.key(11), emb))
  kept = np.all(out == np.asarray(emb), axis=(1, 2))
  zeroed = np.all(out == 0, axis=(1, 2))
  assert np.all(kept ^ zeroed)  # every sample is either intact or entirely zero
  # Binomial(20000, 0.8): sd 0.0028; 5 sd.
  assert abs(kept.mean() - 0.8) < 5 * np.sqrt(0.16 / n_samples)
  assert out.dtype == np.float32
  none_kept = cl.drop_text_embeddings(jax.random.key(12), emb[:64], rate=1.0)
  np.testing.assert_array_equal(none_kept, 0)
  with pytest.raises(ValueError, match=r"\[B, X, E\]"):
    cl.drop_text_embeddings(jax.random.key(0), emb[0])
