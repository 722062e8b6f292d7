"""Imaginer (tiny random tokenizer + DiT) and the imagination cache (round trip, resume, checks)."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from d4m_jax import text as text_lib
from d4m_jax.act import config as act_config
from d4m_jax.act import dataset as act_data
from d4m_jax.act import imagination
from d4m_jax.data import episodes as episodes_lib
from d4m_jax.models import dit, dit_config
from d4m_jax.tokenizer import config as tok_config
from d4m_jax.tokenizer import vae

TEXT_LEN, TEXT_DIM = 4, 32  # the tiny DiT's cross-attention width


@pytest.fixture(scope="module")
def models(random_params):
  tcfg = tok_config.tiny_config(base_dim=4, num_res_blocks=1)
  tok_graphdef, tok_abstract = vae.init_abstract(tcfg)
  dcfg = dit_config.tiny_config(dtype="float32")
  dit_graphdef, dit_abstract = dit.init_abstract(dcfg)
  tok = jax.tree.map(jnp.asarray, random_params(tok_abstract, 0))
  net = jax.tree.map(jnp.asarray, random_params(dit_abstract, 1))
  return (tok_graphdef, tok, tcfg), (dit_graphdef, net), dcfg


@pytest.fixture(scope="module")
def imaginer(models):
  tokenizer, net, _ = models
  # 9 decoded frames (3 latent frames of 4 x 4 at 32 x 32) cut to the tiny action model's 8.
  cfg = imagination.ImaginerConfig.for_act(act_config.get_config("tiny"), num_frames=9,
                                           resolution=(32, 32), num_steps=2)
  assert (cfg.num_imagined, cfg.imagined_size) == (8, 32)
  return imagination.Imaginer(tokenizer, net, cfg)


def _inputs(b=2, size=16, seed=0):  # 16: the episode files' frames, so one compiled shape
  rng = np.random.default_rng(seed)
  frames = rng.integers(0, 256, (b, size, size, 3), dtype=np.uint8)
  return frames, rng.standard_normal((b, TEXT_LEN, TEXT_DIM)).astype(np.float32)


def test_imaginer_shapes_determinism_and_rng(imaginer):
  frames, text = _inputs()
  a = np.asarray(imaginer(frames, text, jax.random.key(0)))
  assert a.shape == (2, 8, 32, 32, 3) and a.dtype == np.uint8
  np.testing.assert_array_equal(a, np.asarray(imaginer(frames, text, jax.random.key(0))))
  b = np.asarray(imaginer(frames, text, jax.random.key(1)))
  # Another key is other noise and so another video; a few gray levels at least.
  assert np.abs(a.astype(float) - b).mean() > 1.0
  # The condition frame matters too: another first frame, the same key, another video.
  c = np.asarray(imaginer(frames[::-1], text, jax.random.key(0)))
  assert np.abs(a[0].astype(float) - c[0]).mean() > 1.0
  # Frame 0 is the condition frame: the tokenizer's reconstruction of the (resized) input, since
  # the causal decoder's first frame reads only the first latent. 1 gray level: float rounding
  # of the whole-clip vs one-frame decode.
  tok_graphdef, tok_params = imaginer.tok_graphdef, imaginer.params["tokenizer"]

  @jax.jit
  def reconstruct(p, f):
    x = jax.image.resize(vae.pixels_to_unit(f), (2, 32, 32, 3), "linear", antialias=True)
    return vae.unit_to_uint8(vae.decode(tok_graphdef, p, vae.encode(tok_graphdef, p, x[:, None]),
                                        "config")[:, 0])

  recon = np.asarray(reconstruct(tok_params, frames)).astype(int)
  assert np.abs(a[:, 0].astype(int) - recon).max() <= 1
  assert np.abs(a[:, 1].astype(int) - recon).mean() > 1.0  # later frames are generated
  # Traceable at other batch sizes without compiling (the policy batches over environments).
  f3, t3 = _inputs(b=3, size=40)
  out = jax.eval_shape(imaginer.apply, imaginer.params, f3, t3, jax.random.key(0))
  assert out.shape == (3, 8, 32, 32, 3) and out.dtype == jnp.uint8
  assert list(imaginer.frame_steps) == [0, 1, 2, 3, 4, 5, 6, 8]  # 9 -> 8, first and last kept


def test_teacher_sampler_and_bad_settings(models):
  tokenizer, net, _ = models
  cfg = imagination.ImaginerConfig(num_frames=5, resolution=(16, 16), num_imagined=5,
                                   imagined_size=16, sampler="teacher", num_steps=1)
  frames, text = _inputs(b=1)
  out = np.asarray(imagination.Imaginer(tokenizer, net, cfg)(frames, text, jax.random.key(0)))
  assert out.shape == (1, 5, 16, 16, 3) and out.dtype == np.uint8
  with pytest.raises(ValueError, match="1 \\+ 4 k"):
    imagination.Imaginer(tokenizer, net, imagination.ImaginerConfig(num_frames=8))
  with pytest.raises(ValueError, match="multiples"):
    imagination.Imaginer(tokenizer, net, imagination.ImaginerConfig(resolution=(20, 20)))


def test_from_dirs_loads_the_saved_tokenizer_and_dit(tmp_path, models):
  from d4m_jax.export import checkpoints, families
  from d4m_jax.tokenizer import saved

  tokenizer, (_, dit_params), _ = models
  saved.save_tokenizer(tmp_path / "tok", tokenizer[1], tokenizer[2])
  checkpoints.write_params(str(tmp_path / "dit"), dit_params, family=families.get_family("dit"),
                           preset="tiny", overrides={"dtype": "float32"})
  loaded = imagination.Imaginer.from_dirs(str(tmp_path / "tok"), str(tmp_path / "dit"),
                                          imagination.ImaginerConfig(num_frames=9,
                                                                     resolution=(32, 32)))
  for name, want in (("tokenizer", tokenizer[1]), ("dit", dit_params)):
    got = jax.tree.leaves(loaded.params[name])
    assert len(got) == len(jax.tree.leaves(want))
    for g, w in zip(got, jax.tree.leaves(want)):
      np.testing.assert_array_equal(np.asarray(g), np.asarray(w))  # float32 both ways: exact


# --- cache ---------------------------------------------------------------------------------------


def _act_cfg(**kw):
  return act_config.get_config("tiny", **kw)


class CountingImagine:
  """A deterministic imagine_fn that records its calls and keys: keyframe k of a demo is its
  first frame plus k, with the call number in channel 2, so the cache test can tell demos,
  frames and batches apart."""

  def __init__(self, k=8, size=32):
    self.k, self.size, self.calls, self.keys = k, size, 0, []

  def __call__(self, frames, text, key):
    self.calls += 1
    self.keys.append(np.asarray(jax.random.key_data(key)))
    assert len(text) == len(frames)
    b = len(frames)
    video = frames[:, 0, 0, None, :].astype(np.int64) + np.arange(self.k)[None, :, None]
    video = np.broadcast_to(video[:, :, None, None, :], (b, self.k, self.size, self.size, 3))
    video = video.copy()
    video[..., 2] = self.calls
    return video.astype(np.uint8)


@pytest.fixture
def two_files(write_act_episodes):
  files = [write_act_episodes("a", [5, 12, 7]), write_act_episodes("b", [9])]
  with episodes_lib.EpisodeDataset(files) as episodes:
    yield episodes


def test_cache_round_trip_and_resume(two_files, tmp_path):
  cfg, fn = _act_cfg(), CountingImagine()
  text = text_lib.HashTextEncoder(length=TEXT_LEN, dim=TEXT_DIM)
  out = str(tmp_path / "cache")
  paths = imagination.build_imagination_cache(two_files, fn, text, out, 2, cfg,
                                              producer={"world_model": "w"}, progress=False)
  assert [os.path.basename(p) for p in paths] == ["a_demo_imagined.hdf5", "b_demo_imagined.hdf5"]
  assert fn.calls == 3  # a: 2 batches of 2 (the second padded), b: 1
  cache = imagination.ImaginationCache(out, two_files, cfg)
  for e, info in enumerate(two_files.infos):
    video = cache.imagined(e)
    assert video.shape == (8, 32, 32, 3) and video.dtype == np.uint8
    np.testing.assert_array_equal(video[:, 0, 0, 0], np.arange(8))  # first frame (t = 0) + k
    assert np.all(video[..., 1] == int(info.demo[5:]) + np.arange(8)[:, None, None])
  assert cache.producers[two_files.files[0]] == {"world_model": "w", "seed": 0}
  # Demos 0, 1 are call 1; demo 2 (padded) call 2; file b call 3. Batch j of file k has key
  # fold_in(fold_in(key(seed), k), j), whatever was built before (resume gives the same keys).
  assert [int(cache.imagined(e)[0, 0, 0, 2]) for e in range(4)] == [1, 1, 2, 3]
  root = jax.random.key(0)
  want = [jax.random.fold_in(jax.random.fold_in(root, k), j) for k, j in ((0, 0), (0, 1), (1, 0))]
  for got, w in zip(fn.keys, want):
    np.testing.assert_array_equal(got, jax.random.key_data(w))
  cache.close()
  # The cache is an ActionDataset source like the oracle.
  ds = act_data.ActionDataset(two_files, cfg, act_data.fit_normalizer(two_files), cache,
                              text_lib.HashTextEncoder(length=6, dim=cfg.text_dim))
  np.testing.assert_array_equal(ds.example(5)["imagined"], cache.imagined(1))
  # Resume: complete files are skipped (no call, file untouched); a lost one is rebuilt alone.
  mtime = os.stat(paths[0]).st_mtime_ns
  os.remove(paths[1])
  imagination.build_imagination_cache(two_files, fn, text, out, 2, cfg,
                                      producer={"world_model": "w"}, progress=False)
  assert fn.calls == 4 and os.stat(paths[0]).st_mtime_ns == mtime and os.path.isfile(paths[1])
  assert not [n for n in os.listdir(out) if n.startswith(".")]  # no temporaries left
  with pytest.raises(ValueError, match="producer"):
    imagination.build_imagination_cache(two_files, fn, text, out, 2, cfg,
                                        producer={"world_model": "other"}, progress=False)


def test_cache_mismatch_and_missing_errors(two_files, write_act_episodes, tmp_path):
  cfg = _act_cfg()
  out = str(tmp_path / "cache")
  text = text_lib.HashTextEncoder(length=TEXT_LEN, dim=TEXT_DIM)
  imagination.build_imagination_cache(two_files, CountingImagine(), text, out, 4, cfg,
                                      producer={}, progress=False)
  with pytest.raises(ValueError, match=r"a_demo_imagined\.hdf5.*num_imagined is 8, expected 16"):
    imagination.ImaginationCache(out, two_files, _act_cfg(num_imagined=16))
  # Same file name, other demos (a re-collected task): refused, naming what differs.
  path = write_act_episodes("a", [5, 12], directory=tmp_path / "other")
  with episodes_lib.EpisodeDataset([path]) as changed:
    with pytest.raises(ValueError, match="demos is"):
      imagination.ImaginationCache(out, changed, cfg)
  with pytest.raises(FileNotFoundError, match="no imagination cache"):
    imagination.ImaginationCache(str(tmp_path / "empty"), two_files, cfg)
  with pytest.raises(ValueError, match=r"expected \(4, 8, 32, 32, 3\) uint8"):
    imagination.build_imagination_cache(two_files, CountingImagine(k=3), text,
                                        str(tmp_path / "bad"), 4, cfg, producer={},
                                        progress=False)
  assert not os.listdir(tmp_path / "bad")  # the failed file was never published


def test_imaginer_fills_the_cache_end_to_end(imaginer, two_files, tmp_path):
  cfg = _act_cfg()
  text = text_lib.HashTextEncoder(length=TEXT_LEN, dim=TEXT_DIM)
  imagination.build_imagination_cache(two_files, imaginer, text, str(tmp_path), 2, cfg,
                                      producer={"sampler": "student", "steps": 2},
                                      progress=False, seed=5)
  cache = imagination.ImaginationCache(str(tmp_path), two_files, cfg)
  first = np.stack([two_files.frames(e, "agentview_rgb", [0])[0] for e in (0, 1)])
  emb = text.encode([two_files.infos[0].language] * 2)
  key = jax.random.fold_in(jax.random.fold_in(jax.random.key(5), 0), 0)
  expected = np.asarray(imaginer(first, emb, key))  # file 0, batch 0
  np.testing.assert_array_equal(cache.imagined(0), expected[0])
  np.testing.assert_array_equal(cache.imagined(1), expected[1])
  cache.close()
