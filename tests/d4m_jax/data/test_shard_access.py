"""Latent shards: memory-mapped random access, metadata, and the EpochLoader source interface."""

import numpy as np
import pytest

from d4m_jax.data import latent_shards


def test_memory_mapped_reads_match_np_load(tmp_path):
  rng = np.random.default_rng(0)
  lat = rng.normal(size=(5, 2, 3, 3, 16)).astype(np.float16)
  txt = rng.normal(size=(5, 4, 8)).astype(np.float32)
  latent_shards.write_shard(tmp_path / "shard-00000.npz", lat, txt,
                            language=np.array(["a", "bb", "ccc", "d", "e"]),
                            source_steps=np.arange(15).reshape(5, 3))
  np.savez_compressed(tmp_path / "shard-00001.npz", latent=lat[:2], text=txt[:2])
  arrays = latent_shards.open_arrays(str(tmp_path / "shard-00000.npz"))
  assert isinstance(arrays["latent"], np.memmap) and isinstance(arrays["language"], np.memmap)
  np.testing.assert_array_equal(arrays["latent"], lat)
  compressed = latent_shards.open_arrays(str(tmp_path / "shard-00001.npz"))
  assert not isinstance(compressed["latent"], np.memmap)  # falls back to np.load
  ds = latent_shards.LatentShardDataset(tmp_path, batch_size=2, text_tokens=6)
  assert len(ds) == 7
  ex = ds.example(6)  # the compressed shard's second clip
  np.testing.assert_array_equal(ex["latent"], lat[1].astype(np.float32))
  np.testing.assert_array_equal(ex["text"][:4], txt[1])
  assert ex["text"].shape == (6, 8) and not ex["text"][4:].any()  # zero-padded to text_tokens
  meta = ds.metadata(2)
  assert str(meta["language"]) == "ccc" and meta["source_steps"].tolist() == [6, 7, 8]
  with pytest.raises(ValueError, match=r"metadata 'language' has shape \(4,\), expected leading "
                     r"N = 5"):
    latent_shards.write_shard(tmp_path / "x.npz", lat, txt, language=np.array(["a"] * 4))
  (tmp_path / "shard-00002.npz").write_bytes(b"not a zip")
  with pytest.raises(ValueError, match="shard-00002.npz: not a readable .npz shard"):
    latent_shards.LatentShardDataset(tmp_path, batch_size=2, text_tokens=6)
