"""VideoVAE interface: frame mapping, causality, chunked == whole-clip, input checks."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from d4m_jax.tokenizer import config as tok_config
from d4m_jax.tokenizer import vae

H = W = 16  # 2 x 2 latent positions; every test uses batch 2 so they share compiled programs


@functools.lru_cache(maxsize=None)
def _encoder(graphdef, window):
  return jax.jit(lambda p, v: vae.encode(graphdef, p, v, window))


@functools.lru_cache(maxsize=None)
def _decoder(graphdef, window):
  return jax.jit(lambda p, z: vae.decode(graphdef, p, z, window))


def _encode(model, video, window=None):
  graphdef, params = model
  return np.asarray(_encoder(graphdef, window)(params, video))


def _decode(model, z, window=None):
  graphdef, params = model
  return np.asarray(_decoder(graphdef, window)(params, z))


@pytest.mark.parametrize("k", [0, 1, 2])
def test_shapes_for_1_plus_4k_frames(small_vae, small_cfg, random_video, k):
  video = random_video((2, 1 + 4 * k, H, W, 3), seed=k)
  z = _encode(small_vae, video)
  assert z.shape == (2, 1 + k, H // 8, W // 8, 16)
  assert z.dtype == np.float32 and np.all(np.isfinite(z))
  assert small_cfg.latent_frames(1 + 4 * k) == 1 + k
  recon = _decode(small_vae, z)
  assert recon.shape == video.shape and recon.dtype == np.float32
  assert small_cfg.pixel_frames(1 + k) == 1 + 4 * k


def test_wan21_interface_shapes_via_eval_shape():
  # The released architecture maps a 17-frame 64 x 96 clip to [5, 8, 12, 16] latents.
  cfg = tok_config.get_preset("wan2.1")
  graphdef, abstract = vae.init_abstract(cfg)
  video = jax.ShapeDtypeStruct((1, 17, 64, 96, 3), jnp.uint8)
  z = jax.eval_shape(lambda p, v: vae.encode(graphdef, p, v, 4), abstract, video)
  assert z.shape == (1, 5, 8, 12, 16)
  x = jax.eval_shape(lambda p, z: vae.decode(graphdef, p, z), abstract, z)
  assert x.shape == (1, 17, 64, 96, 3)
  assert (cfg.spatial_compression, cfg.temporal_compression) == (8, 4)


def test_first_latent_frame_depends_only_on_first_frame(small_vae, random_video):
  video = random_video((2, 9, H, W, 3), seed=3)
  other = video.copy()
  other[:, 1:] = random_video((2, 8, H, W, 3), seed=4)
  z, z2 = _encode(small_vae, video), _encode(small_vae, other)
  # Frame 0's latent is computed from identical inputs and zero padding in both runs; the
  # tolerance only absorbs reassociation inside XLA's convolutions.
  np.testing.assert_allclose(z2[:, 0], z[:, 0], atol=1e-5, rtol=0)
  assert np.abs(z2[:, 1:] - z[:, 1:]).max() > 1e-2  # ... and the later latents did change


def test_latent_frames_0_1_do_not_see_frame_5(small_vae, random_video):
  video = random_video((2, 9, H, W, 3), seed=5)
  other = video.copy()
  other[:, 5] = 255 - other[:, 5]
  z, z2 = _encode(small_vae, video), _encode(small_vae, other)
  np.testing.assert_allclose(z2[:, :2], z[:, :2], atol=1e-5, rtol=0)
  assert np.abs(z2[:, 2] - z[:, 2]).max() > 1e-2  # latent frame 2 covers pixel frames 5-8


def test_decoder_is_causal(small_vae):
  rng = np.random.default_rng(6)
  z = rng.standard_normal((2, 3, 2, 2, 16)).astype(np.float32)
  z2 = z.copy()
  z2[:, 2] += 1.0
  x, x2 = _decode(small_vae, z), _decode(small_vae, z2)
  # Latent frame 2 decodes to pixel frames 5-8; frames 0-4 must not move.
  np.testing.assert_allclose(x2[:, :5], x[:, :5], atol=1e-5, rtol=0)
  assert np.abs(x2[:, 5:] - x[:, 5:]).max() > 1e-3


# Chunked runs evaluate the same sums as the whole clip, but XLA convolves differently shaped
# arrays, so float32 results may differ by reassociation: latents and pixels are O(1), and
# 1e-4 absolute is ~100x the float32 rounding of a few hundred-term sums.
_CHUNK_ATOL = 1e-4


@pytest.mark.parametrize("frames,window", [(9, 4), (9, 8), (13, 8)])
def test_chunked_encoding_matches_whole_clip(small_vae, random_video, frames, window):
  # (9, 4): two full windows through lax.scan; (9, 8): one window; (13, 8): a window plus a
  # 4-frame remainder (upstream's extra chunk).
  video = random_video((2, frames, H, W, 3), seed=frames + window)
  whole = _encode(small_vae, video, None)
  np.testing.assert_allclose(_encode(small_vae, video, window), whole, atol=_CHUNK_ATOL, rtol=0)


@pytest.mark.parametrize("window", [1, 2])
def test_chunked_decoding_matches_whole_clip(small_vae, window):
  z = np.random.default_rng(7).standard_normal((2, 3, 2, 2, 16)).astype(np.float32)
  whole = _decode(small_vae, z, None)
  np.testing.assert_allclose(_decode(small_vae, z, window), whole, atol=_CHUNK_ATOL, rtol=0)


def test_encode_is_the_normalised_posterior_mean(small_vae, small_cfg, random_video):
  video = random_video((2, 5, H, W, 3), seed=8)
  graphdef, params = small_vae
  mu, logvar = jax.jit(lambda p, v: nnx.merge(graphdef, p).moments(v))(params, video)
  assert mu.shape == logvar.shape == (2, 2, 2, 2, 16)
  z = _encode(small_vae, video)
  np.testing.assert_allclose(vae.denormalize_latent(z, small_cfg), mu, atol=1e-5)


def test_normalisation_uses_per_channel_statistics():
  cfg = tok_config.get_preset("wan2.1")
  mean, std = np.asarray(cfg.latent_mean), np.asarray(cfg.latent_std)
  assert mean[0] == pytest.approx(-0.7571) and std[0] == pytest.approx(2.8184)
  mu = np.random.default_rng(9).standard_normal((1, 2, 1, 1, 16)).astype(np.float32) * 3
  z = np.asarray(vae.normalize_latent(mu, cfg))
  np.testing.assert_allclose(z, (mu - mean) / std, rtol=1e-6)
  np.testing.assert_allclose(vae.denormalize_latent(z, cfg), mu, rtol=1e-5, atol=1e-6)


def test_pixel_conversions():
  x = np.array([0, 1, 127, 128, 255], np.uint8).reshape(1, 1, 1, 5, 1)
  unit = np.asarray(vae.pixels_to_unit(jnp.asarray(x)))
  np.testing.assert_allclose(unit.ravel(), x.ravel() / 127.5 - 1.0, atol=1e-7, rtol=0)  # f32
  assert np.array_equal(np.asarray(vae.unit_to_uint8(unit)), x)
  assert np.asarray(vae.unit_to_uint8(jnp.array([-3.0, 3.0]))).tolist() == [0, 255]


@pytest.mark.parametrize("shape,match", [
  ((1, 4, 16, 16, 3), r"4 frames; expected 1 \+ 4 k"),
  ((1, 5, 12, 16, 3), r"multiples of 8"),
  ((1, 5, 16, 16, 1), r"channels last"),
  ((5, 16, 16, 3), r"expected \[B, T, H, W, 3\]"),
])
def test_bad_video_shapes_raise(small_cfg, shape, match):
  with pytest.raises(ValueError, match=match):
    vae.check_video(np.zeros(shape, np.uint8), small_cfg)


def test_bad_window_and_latent_raise(small_vae, small_cfg):
  graphdef, params = small_vae
  with pytest.raises(ValueError, match="window 6 must be a positive multiple"):
    vae.encode(graphdef, params, np.zeros((1, 5, 16, 16, 3), np.uint8), 6)
  with pytest.raises(ValueError, match=r"expected \[B, T', h, w, 16\]"):
    vae.check_latent(np.zeros((1, 2, 2, 2, 8)), small_cfg)
  with pytest.raises(TypeError, match="neither uint8 nor floating"):
    vae.pixels_to_unit(jnp.zeros((1, 1, 8, 8, 3), jnp.int32))
