"""DiT <-> upstream Cosmos-Predict2 state dicts: round trips, the 2B key table, error listing."""

import math

import jax
import ml_dtypes
import numpy as np
import pytest
from flax import nnx

from d4m_jax.export import convert, families, tensor_files
from d4m_jax.export import upstream_names as names
from d4m_jax.models import dit, dit_config

FAMILY = families.DIT


def _random_params(cfg, seed=0):
  # Random values in every leaf: a round trip that swaps, transposes or mis-stacks any tensor
  # changes values (an initialised net has all-ones norms and all-zero modulation weights).
  rng = np.random.default_rng(seed)
  abstract = dit.init_abstract(cfg)[1]
  return jax.tree.map(lambda s: rng.standard_normal(s.shape).astype(s.dtype), abstract)


def _pure(state):
  return nnx.to_pure_dict(state)


def _assert_bit_exact(a, b):
  pa = jax.tree_util.tree_leaves_with_path(_pure(a))
  pb = jax.tree_util.tree_leaves_with_path(_pure(b))
  assert [p for p, _ in pa] == [p for p, _ in pb]
  for (path, x), (_, y) in zip(pa, pb):
    assert x.dtype == y.dtype and x.shape == y.shape, jax.tree_util.keystr(path)
    assert np.array_equal(x.view(np.uint8), y.view(np.uint8)), jax.tree_util.keystr(path)


@pytest.fixture(scope="module")
def tiny():
  cfg = dit_config.get_preset("tiny", num_blocks=3)  # 3 blocks: a mis-stacked layer shows
  return cfg, _random_params(cfg)


def test_fp32_export_import_is_bit_exact(tiny, tmp_path):
  cfg, params = tiny
  out = tmp_path / "dit.safetensors"
  summary = convert.export_params(params, FAMILY, cfg, out, preset="tiny")
  back = convert.import_params(out, FAMILY, cfg)
  _assert_bit_exact(params, back)
  assert summary["num_tensors"] == 4 + 3 * 20 + 3
  assert summary["num_parameters"] == dit.param_count(dit.init_abstract(cfg)[1])
  assert summary["config"]["num_blocks"] == 3 and summary["config"]["model_channels"] == 64


def test_export_layout_is_upstream(tiny, tmp_path):
  cfg, params = tiny
  out = tmp_path / "dit.safetensors"
  convert.export_params(params, FAMILY, cfg, out, preset="tiny")
  with tensor_files.StateDictFile(out) as f:
    assert f.keys() == list(FAMILY.upstream_shapes(cfg))  # upstream state_dict order
    assert all(k.startswith("net.") for k in f.keys())
    q = f.get("net.blocks.2.self_attn.q_proj.weight")
    # Linear [out, in] = our kernel [in, out] transposed; block 2 of the stacked axis.
    kernel = np.asarray(params["blocks"]["self_attn"]["q_proj"]["kernel"])
    np.testing.assert_array_equal(q, kernel[2].T)
    k = f.get("net.blocks.0.cross_attn.k_proj.weight")
    assert k.shape == (64, 32)  # [D, crossattn_emb_channels]
    norm = f.get("net.t_embedding_norm.weight")
    np.testing.assert_array_equal(norm, np.asarray(params["t_embedding_norm"]["scale"]))
    assert f.metadata["format"] == "pt"


def test_bf16_export_round_trips_within_bf16_rounding(tiny, tmp_path):
  cfg, params = tiny
  out = tmp_path / "dit_bf16.safetensors"
  convert.export_params(params, FAMILY, cfg, out, preset="tiny", dtype="bf16")
  with tensor_files.StateDictFile(out) as f:
    assert {f.get(k).dtype for k in f.keys()} == {np.dtype(ml_dtypes.bfloat16)}
  back = convert.import_params(out, FAMILY, cfg)
  for x, y in zip(jax.tree.leaves(_pure(params)), jax.tree.leaves(_pure(back))):
    assert y.dtype == np.float32
    # Exactly the round-to-nearest-even bf16 value; that is within half a bf16 ulp (8
    # significant bits), i.e. |error| <= 2^-8 |x|.
    np.testing.assert_array_equal(y, x.astype(ml_dtypes.bfloat16).astype(np.float32))
    assert np.all(np.abs(y - x) <= np.abs(x) * 2.0**-8)


def test_pt_round_trip_with_ema_choice_and_buffers(tiny, tmp_path):
  torch = pytest.importorskip("torch")
  cfg, params = tiny
  ema = _random_params(cfg, seed=1)
  sd = {k: torch.from_numpy(v) for k, v in names.iter_upstream(params, cfg)}
  sd.update({names.EMA_PREFIX + k[len(names.PREFIX):]: torch.from_numpy(v)
             for k, v in names.iter_upstream(ema, cfg)})
  # Buffers and counters as in released / training files (cosmos_dit.md section 2).
  sd["net.pos_embedder.seq"] = torch.arange(128, dtype=torch.float32)
  sd["net.pos_embedder.dim_spatial_range"] = torch.zeros(21)
  sd["net_ema.pos_embedder.dim_temporal_range"] = torch.zeros(22)
  sd["net.accum_iteration"] = torch.tensor(7, dtype=torch.int64)
  sd["net.t_embedding_norm._extra_state"] = torch.zeros(0, dtype=torch.uint8)
  path = tmp_path / "model.pt"
  torch.save(sd, path)
  _assert_bit_exact(ema, convert.import_params(path, FAMILY, cfg))  # EMA when present
  _assert_bit_exact(params, convert.import_params(path, FAMILY, cfg, use_ema=False))


def test_pt_export_loads_in_torch_as_upstream(tiny, tmp_path):
  torch = pytest.importorskip("torch")
  cfg, params = tiny
  out, pt = tmp_path / "dit.safetensors", tmp_path / "dit.pt"
  convert.export_params(params, FAMILY, cfg, out, preset="tiny", dtype="bf16", pt=pt)
  sd = torch.load(pt, weights_only=True)
  from safetensors.torch import load_file

  st = load_file(str(out))
  assert list(sd) == list(st) == list(FAMILY.upstream_shapes(cfg))
  for k, v in sd.items():
    assert v.dtype == torch.bfloat16 and tuple(v.shape) == FAMILY.upstream_shapes(cfg)[k]
    assert torch.equal(v, st[k]), k
  _assert_bit_exact(convert.import_params(out, FAMILY, cfg), convert.import_params(pt, FAMILY, cfg))


def _spec_table(d: int, blocks: int, hd: int, x_in: int) -> dict:
  # cosmos_dit.md section 2, row by row (the 256 LoRA rank, 1024 text width and 64 = 2*2*16
  # output features are fixed across sizes).
  t = {"x_embedder.proj.1.weight": (d, x_in), "t_embedder.1.linear_1.weight": (d, d),
       "t_embedder.1.linear_2.weight": (3 * d, d), "t_embedding_norm.weight": (d,)}
  for i in range(blocks):
    for attn, kv in (("self_attn", d), ("cross_attn", 1024)):
      a = f"blocks.{i}.{attn}"
      t |= {f"{a}.q_proj.weight": (d, d), f"{a}.k_proj.weight": (d, kv),
            f"{a}.v_proj.weight": (d, kv), f"{a}.output_proj.weight": (d, d),
            f"{a}.q_norm.weight": (hd,), f"{a}.k_norm.weight": (hd,)}
    t |= {f"blocks.{i}.mlp.layer1.weight": (4 * d, d), f"blocks.{i}.mlp.layer2.weight": (d, 4 * d)}
    for sub in ("self_attn", "cross_attn", "mlp"):
      t |= {f"blocks.{i}.adaln_modulation_{sub}.1.weight": (256, d),
            f"blocks.{i}.adaln_modulation_{sub}.2.weight": (3 * d, 256)}
  t |= {"final_layer.linear.weight": (64, d), "final_layer.adaln_modulation.1.weight": (256, d),
        "final_layer.adaln_modulation.2.weight": (2 * d, 256)}
  return {"net." + k: v for k, v in t.items()}


@pytest.mark.parametrize("preset,d,blocks,hd,x_in,count", [
  ("cosmos_2b", 2048, 28, 128, 72, 1_956_413_440),
  ("cosmos_0p6b_t2i", 1280, 20, 64, 68, 597_536_000),
])
def test_exported_key_set_and_shapes_equal_spec_table(preset, d, blocks, hd, x_in, count):
  cfg = dit_config.get_preset(preset)
  abstract = jax.eval_shape(lambda: dit.init_abstract(cfg)[1])  # shapes only, nothing allocated
  names.check_params(abstract, cfg)  # our abstract leaves have the shapes the mapping implies
  shapes = FAMILY.upstream_shapes(cfg)  # the exporter's header
  assert shapes == _spec_table(d, blocks, hd, x_in)
  assert sum(math.prod(s) for s in shapes.values()) == count == dit.param_count(abstract)


def test_mismatched_files_give_one_error_listing_every_problem(tiny, import_error):
  cfg, params = tiny
  sd = names.to_upstream(params, cfg)
  del sd["net.blocks.1.mlp.layer2.weight"]
  del sd["net.final_layer.linear.weight"]
  sd["net.blocks.0.self_attn.v_norm.weight"] = np.ones(16, np.float32)
  sd["net.logvar.0.weight"] = np.ones((1, 128), np.float32)
  sd["net.blocks.2.cross_attn.k_proj.weight"] = np.ones((64, 1024), np.float32)
  sd["net.pos_embedder.seq"] = np.arange(128, dtype=np.float32)  # a buffer: ignored
  msg, path = import_error(sd, FAMILY, cfg)
  assert str(path) in msg and "5 problem(s)" in msg
  assert "missing: blocks.1.mlp.layer2.weight (expected shape (64, 256))" in msg
  assert "missing: final_layer.linear.weight (expected shape (64, 64))" in msg
  assert "unexpected: blocks.0.self_attn.v_norm.weight (shape (16,))" in msg
  assert "unexpected: logvar.0.weight (shape (1, 128))" in msg
  assert ("shape mismatch: blocks.2.cross_attn.k_proj.weight: got (64, 1024), expected (64, 32)"
          in msg)
  assert "pos_embedder" not in msg


def test_wrong_preset_and_missing_ema_are_reported(tiny, tmp_path):
  cfg, params = tiny
  out = tmp_path / "dit.safetensors"
  convert.export_params(params, FAMILY, cfg, out, preset="tiny")
  with pytest.raises(names.StateDictError, match=r"does not match the upstream DiT.*num_blocks=2"):
    convert.import_params(out, FAMILY, cfg.replace(num_blocks=2))
  with pytest.raises(names.StateDictError, match="no key starts with 'net_ema.'"):
    convert.import_params(out, FAMILY, cfg, use_ema=True)


def test_params_that_do_not_fit_the_config_are_refused_before_writing(tiny, tmp_path):
  cfg, params = tiny
  out = tmp_path / "dit.safetensors"
  with pytest.raises(names.StateDictError, match="blocks/mlp/layer1/kernel: got"):
    convert.export_params(params, FAMILY, cfg.replace(mlp_ratio=2.0), out, preset="tiny")
  assert not out.exists() and list(tmp_path.iterdir()) == []  # no partial or temporary file


def test_from_upstream_in_memory_matches_the_file_path(tiny):
  cfg, params = tiny
  tree = names.from_upstream(names.to_upstream(params, cfg), cfg)
  _assert_bit_exact(params, _fill(cfg, tree))


def _fill(cfg, tree):
  abstract = dit.init_abstract(cfg)[1]
  nnx.replace_by_pure_dict(abstract, tree)
  return abstract
