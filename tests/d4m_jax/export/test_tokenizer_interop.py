"""Tokenizer (Wan2.1 VAE) <-> upstream state dicts through the generic exporter / importer."""

import jax
import ml_dtypes
import numpy as np
import pytest
from flax import nnx

from d4m_jax.export import convert, families, tensor_files
from d4m_jax.tokenizer import config as tok_config
from d4m_jax.tokenizer import upstream_names as tok_names
from d4m_jax.tokenizer import vae

FAMILY = families.TOKENIZER


@pytest.fixture(scope="module")
def tiny():
  cfg = tok_config.get_preset("tiny", base_dim=8)
  rng = np.random.default_rng(0)
  # Random values everywhere (init has all-ones gammas, zero biases), so any swap shows.
  params = jax.tree.map(lambda s: rng.standard_normal(s.shape).astype(s.dtype),
                        vae.init_abstract(cfg)[1])
  return cfg, params


def test_fp32_export_import_is_bit_exact_with_wan_names(tiny, tmp_path):
  cfg, params = tiny
  out = tmp_path / "vae.safetensors"
  summary = convert.export_params(params, FAMILY, cfg, out, preset="tiny")
  with tensor_files.StateDictFile(out) as f:
    shapes = f.shapes()
    assert list(shapes) == [m.upstream for m in tok_names.mappings(cfg)]
    assert shapes["encoder.conv1.weight"] == (8, 3, 3, 3, 3)  # CausalConv3d [O, I, kT, kH, kW]
    assert shapes["decoder.middle.1.norm.gamma"] == (32, 1, 1)  # image RMS_norm
  assert summary["num_parameters"] == tok_config.upstream_param_count(cfg)
  back = convert.import_params(out, FAMILY, cfg)
  for (p, x), y in zip(jax.tree_util.tree_leaves_with_path(nnx.to_pure_dict(params)),
                       jax.tree.leaves(nnx.to_pure_dict(back))):
    assert x.dtype == y.dtype == np.float32 and np.array_equal(x, y), jax.tree_util.keystr(p)


def test_bf16_export_round_trips_within_bf16_rounding(tiny, tmp_path):
  cfg, params = tiny
  out = tmp_path / "vae_bf16.safetensors"
  convert.export_params(params, FAMILY, cfg, out, preset="tiny", dtype="bf16")
  back = convert.import_params(out, FAMILY, cfg)
  pairs = zip(jax.tree.leaves(nnx.to_pure_dict(params)), jax.tree.leaves(nnx.to_pure_dict(back)))
  for x, y in pairs:
    # Round to nearest even: exactly the bf16 value, within half an ulp (2^-8 relative).
    np.testing.assert_array_equal(y, x.astype(ml_dtypes.bfloat16).astype(np.float32))
    assert np.all(np.abs(y - x) <= np.abs(x) * 2.0**-8)


def test_pt_export_round_trips(tiny, tmp_path):
  pytest.importorskip("torch")
  cfg, params = tiny
  out, pt = tmp_path / "vae.safetensors", tmp_path / "vae.pt"
  convert.export_params(params, FAMILY, cfg, out, preset="tiny", pt=pt)
  back = convert.import_params(pt, FAMILY, cfg)
  assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(nnx.to_pure_dict(params)),
                                                  jax.tree.leaves(nnx.to_pure_dict(back))))


def test_mismatched_file_gives_one_error_listing_every_problem(tiny, import_error):
  cfg, params = tiny
  sd = tok_names.to_torch_state_dict(params, cfg)
  del sd["decoder.head.2.bias"]
  sd["encoder.conv1.weight"] = np.zeros((8, 3, 1, 3, 3), np.float32)
  sd["encoder.extra.weight"] = np.zeros(3, np.float32)
  msg, path = import_error(sd, FAMILY, cfg)
  assert str(path) in msg and "3 problem(s)" in msg
  assert "missing: decoder.head.2.bias (expected shape (3,))" in msg
  assert "unexpected: encoder.extra.weight" in msg
  assert ("shape mismatch: encoder.conv1.weight: got (8, 3, 1, 3, 3), expected (8, 3, 3, 3, 3)"
          in msg)
  with pytest.raises(tok_names.StateDictError, match="no EMA copy"):
    convert.import_params(path, FAMILY, cfg, use_ema=True)


def test_wan21_export_header_matches_the_upstream_count():
  cfg = tok_config.get_preset("wan2.1")
  shapes = FAMILY.upstream_shapes(cfg)
  abstract = vae.init_abstract(cfg)[1]  # eval_shape: no allocation
  assert sum(int(np.prod(s)) for s in shapes.values()) == vae.param_count(abstract)
  assert sum(int(np.prod(s)) for s in shapes.values()) == tok_config.upstream_param_count(cfg)
  assert shapes["conv1.weight"] == (32, 32, 1, 1, 1) and shapes["conv2.weight"] == (16, 16, 1, 1, 1)
