"""Text encoders: the deterministic hash encoder and precomputed (Cosmos-layout) embeddings."""

import numpy as np
import pytest

from d4m_jax import text

PROMPTS = [
  "pick up the black bowl next to the plate and place it on the plate",
  "pick up the black bowl on the stove and place it on the plate",
  "put the plate on the bowl",
  "put the bowl on the plate",
]


def test_hash_encoder_layout_determinism_and_padding():
  enc = text.HashTextEncoder()
  emb = enc.encode(PROMPTS)
  assert emb.shape == (4, 512, 1024) and emb.dtype == np.float32
  np.testing.assert_array_equal(emb, text.HashTextEncoder().encode(PROMPTS))  # a new instance
  for e, p in zip(emb, PROMPTS):
    n = len(text.hash_encoder.tokenize(p))
    assert text.prompt_length(e) == n  # content exactly up to the prompt's tokens ...
    assert not np.any(e[n:])  # ... and zeros past it, as Cosmos pads T5 output
    np.testing.assert_allclose(np.sqrt(np.mean(e[:n] ** 2, -1)), 1.0, rtol=1e-5)  # unit RMS
  # Distinct prompts are far apart, even those with the same words in another order.
  flat = emb.reshape(4, -1)
  for i in range(4):
    for j in range(i + 1, 4):
      assert np.linalg.norm(flat[i] - flat[j]) > 0.3 * np.linalg.norm(flat[i]), (i, j)
  # Only case and spacing are ignored; the seed changes the vectors.
  np.testing.assert_array_equal(enc.encode(["Put  the plate on the BOWL"])[0], emb[2])
  assert not np.allclose(text.HashTextEncoder(seed=1).encode(PROMPTS[:1]), emb[:1])
  assert not np.any(enc.encode([""]))


def test_hash_encoder_truncates_and_sizes():
  enc = text.make_text_encoder("hash", length=4, dim=32)
  emb = enc.encode(["one two three four five six"])
  assert emb.shape == (1, 4, 32) and text.prompt_length(emb[0]) == 4
  with pytest.raises(TypeError, match="sequence of prompts"):
    enc.encode("one prompt")


@pytest.mark.parametrize("suffix", [".safetensors", ".npz"])
def test_precomputed_lookup_padding_and_errors(tmp_path, suffix):
  rng = np.random.default_rng(0)
  full = np.zeros((512, 1024), np.float32)
  full[:7] = rng.normal(size=(7, 1024))  # a full-length Cosmos embedding, zeros past 7 tokens
  trimmed = rng.normal(size=(3, 1024)).astype(np.float32)  # Cosmos' trimmed training storage
  path = tmp_path / f"t5{suffix}"
  text.write_precomputed(path, {"open the drawer": full, "close it": trimmed})
  enc = text.make_text_encoder("precomputed", path=str(path))
  out = enc.encode(["close it", " open the drawer "])
  assert out.shape == (2, 512, 1024) and out.dtype == np.float32
  # float16 storage: relative error <= 2^-11 per element.
  np.testing.assert_allclose(out[0, :3], trimmed, rtol=2**-10, atol=1e-3)
  assert not np.any(out[0, 3:])
  np.testing.assert_allclose(out[1], full, rtol=2**-10, atol=1e-3)
  with pytest.raises(KeyError, match=r"no precomputed embedding for prompt 'open the drawers'.*"
                     r"closest: \['open the drawer'\]"):
    enc.encode(["open the drawers"])
  short = text.PrecomputedTextEncoder(path, length=5)
  with pytest.raises(ValueError, match=r"'open the drawer' has 7 nonzero tokens .* more than "
                     r"length 5"):
    short.encode(["open the drawer"])
  narrow = text.PrecomputedTextEncoder(path, dim=512)
  with pytest.raises(ValueError, match=r"'close it' has shape \(3, 1024\), expected \[L <= 512, "
                     r"512\]"):
    narrow.encode(["close it"])


def test_precomputed_directory_and_duplicates(tmp_path):
  a = np.ones((2, 16), np.float32)
  text.write_precomputed(tmp_path / "a.npz", {"x": a})
  text.write_precomputed(tmp_path / "b.safetensors", {"y": 2 * a})
  enc = text.PrecomputedTextEncoder(tmp_path, length=4, dim=16)
  assert enc.prompts == ["x", "y"]
  np.testing.assert_array_equal(enc.encode(["y"])[0, :2], 2 * a)
  text.write_precomputed(tmp_path / "c.npz", {"x": a})
  with pytest.raises(ValueError, match=r"c.npz: prompt 'x' is also stored in .*a.npz"):
    text.PrecomputedTextEncoder(tmp_path, length=4, dim=16)
  (tmp_path / "bad.npz").write_bytes(b"garbage")
  with pytest.raises(ValueError, match="bad.npz: not a readable .npz file"):
    text.PrecomputedTextEncoder(tmp_path / "bad.npz")
  with pytest.raises(ValueError, match="unknown text encoder kind 't5'"):
    text.make_text_encoder("t5")
