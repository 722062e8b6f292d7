"""Synthetic latent videos and on-disk latent shards."""

import os

import numpy as np
import pytest

from d4m_jax.data import latent_shards, synthetic


def test_synthetic_batches_are_deterministic_structured_and_normalised():
  ds = synthetic.SyntheticLatentVideos(batch_size=3, frames=5, height=12, width=10, text_tokens=6,
                                       text_dim=8, prompt_tokens=2)
  a, b, c = ds.batch(4), ds.batch(4), ds.batch(5)
  np.testing.assert_array_equal(a["latent"], b["latent"])
  assert not np.allclose(a["latent"], c["latent"])
  assert a["latent"].shape == (3, 5, 12, 10, 16) and a["text"].shape == (3, 6, 8)
  assert abs(float(np.sqrt(np.mean(a["latent"] ** 2))) - 1.0) < 1e-3
  assert not a["text"][:, 2:].any() and a["text"][:, :2].any()  # zero-padded prompt tokens
  # Motion: consecutive frames differ but are strongly correlated (smoothly moving blobs).
  f0, f1 = a["latent"][:, 0].ravel(), a["latent"][:, 1].ravel()
  assert 0.3 < np.corrcoef(f0, f1)[0, 1] < 0.9999


def _write(tmp_path, n_shards=2, n=3, t=4, x=5, e=8):
  rng = np.random.default_rng(0)
  data = []
  for i in range(n_shards):
    lat = rng.normal(size=(n, t, 6, 6, 16)).astype(np.float16)
    txt = rng.normal(size=(n, x, e)).astype(np.float16)
    latent_shards.write_shard(tmp_path / f"shard-{i:05d}.npz", lat, txt)
    data.append((lat, txt))
  return data


def test_shard_dataset_reads_pads_and_samples_deterministically(tmp_path):
  data = _write(tmp_path)
  ds = latent_shards.LatentShardDataset(tmp_path, batch_size=4, text_tokens=9, seed=1)
  assert len(ds) == 6 and ds.clip_shape == (4, 6, 6, 16) and ds.text_dim == 8
  lat, txt = ds.clip(4)  # second shard, row 1
  np.testing.assert_array_equal(lat, data[1][0][1].astype(np.float32))
  np.testing.assert_array_equal(txt[:5], data[1][1][1].astype(np.float32))
  assert not txt[5:].any()
  b1, b2 = ds.batch(3), ds.batch(3)
  np.testing.assert_array_equal(b1["latent"], b2["latent"])
  assert b1["latent"].dtype == np.float32 and b1["text"].shape == (4, 9, 8)
  assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]  # atomic writes left no temp


def test_shard_dataset_errors_name_the_file(tmp_path):
  _write(tmp_path)
  np.savez(tmp_path / "shard-00009.npz", latent=np.zeros((2, 4, 6, 7, 16)), text=np.zeros((2, 5, 8)))
  with pytest.raises(ValueError, match=r"shard-00009.npz.*clip shape"):
    latent_shards.LatentShardDataset(tmp_path, batch_size=2, text_tokens=9)
  os.remove(tmp_path / "shard-00009.npz")
  np.savez(tmp_path / "shard-00008.npz", latent=np.zeros((2, 4, 6, 6, 16)))
  with pytest.raises(ValueError, match=r"shard-00008.npz.*missing array 'text'"):
    latent_shards.LatentShardDataset(tmp_path, batch_size=2, text_tokens=9)
  with pytest.raises(ValueError, match="text tokens"):
    os.remove(tmp_path / "shard-00008.npz")
    latent_shards.LatentShardDataset(tmp_path, batch_size=2, text_tokens=3)
  with pytest.raises(FileNotFoundError):
    latent_shards.LatentShardDataset(tmp_path / "nope", batch_size=2, text_tokens=3)
