"""Action model <-> PyTorch state dicts: the ``act`` export family and the PyTorch module."""

import functools
import math

import jax
import numpy as np
import pytest
from flax import nnx

from d4m_jax.act import config as act_config
from d4m_jax.act import model as model_lib
from d4m_jax.act import train as act_train
from d4m_jax.act import upstream_names as act_names
from d4m_jax.export import convert, families, tensor_files

FAMILY = families.ACT
# The non-default branches in one config: pre-norm (final encoder norm), GELU, every text row as
# a token (6 rows truncated to 5, the last of them zero padding, so the key-padding mask is live),
# no imagined video and no CVAE (their parameters must vanish from the names).
VARIANT = dict(pre_norm=True, activation="gelu", text_tokens="all", max_text_tokens=5,
               use_imagination=False, use_vae=False)


def _random_params(cfg, seed):
  # Random values everywhere (init has unit norm scales and zero biases), so any swap of
  # q / k / v, scale / bias or transposition shows. 0.3 keeps the deep ReLU stack O(1).
  rng = np.random.default_rng(seed)
  return jax.tree.map(lambda s: (0.3 * rng.standard_normal(s.shape)).astype(np.float32),
                      model_lib.init_abstract(cfg)[1])


def _leaves(params):
  return jax.tree_util.tree_leaves_with_path(nnx.to_pure_dict(params))


@pytest.fixture(scope="module")
def tiny():
  cfg = act_config.get_config("tiny")
  return cfg, _random_params(cfg, 0)


@pytest.fixture(scope="module")
def exported(tiny, tmp_path_factory):
  cfg, params = tiny
  out = tmp_path_factory.mktemp("act") / "act.safetensors"
  summary = convert.export_params(params, FAMILY, cfg, out, preset="tiny")
  return out, summary


@pytest.mark.parametrize("preset", ["tiny", "small", "act_base"])
def test_names_cover_every_parameter_once(preset):
  for cfg in (act_config.get_config(preset), act_config.get_config(preset, **VARIANT)):
    abstract = model_lib.init_abstract(cfg)[1]
    ours = {tuple(getattr(k, "key", getattr(k, "idx", None)) for k in p): tuple(v.shape)
            for p, v in _leaves(abstract)}
    mapped = [(path, shape) for m in act_names.mappings(cfg)
              for path, shape in zip(m.paths, m.part_shapes)]
    assert len(mapped) == len(ours) and dict(mapped) == ours
    summary = FAMILY.describe(cfg, preset)
    assert summary["num_parameters"] == sum(math.prod(s) for s in ours.values())


def test_fp32_export_import_is_bit_exact(tiny, exported):
  cfg, params = tiny
  out, summary = exported
  assert summary["num_tensors"] == 104 and summary["num_parameters"] == 46207
  back = convert.import_params(out, FAMILY, cfg)
  pairs = zip(_leaves(params), jax.tree.leaves(nnx.to_pure_dict(back)))
  for (p, x), y in pairs:
    assert y.dtype == np.float32 and np.array_equal(x, y), jax.tree_util.keystr(p)


def test_layouts_follow_pytorch_and_lerobot_names(tiny):
  cfg, params = tiny
  sd = act_names.to_torch_state_dict(params, cfg)
  assert list(sd) == [m.upstream for m in act_names.mappings(cfg)]
  attn = nnx.to_pure_dict(params)["encoder"]["layers"][0]["self_attn"]
  w = sd["model.encoder.layers.0.self_attn.in_proj_weight"]  # [q; k; v] rows, each [out, in]
  assert w.shape == (96, 32)
  np.testing.assert_array_equal(w[32:64], attn["k_proj"]["kernel"].T)
  stem = nnx.to_pure_dict(params)["vision"]["stem_conv"]["kernel"]  # [kh, kw, I, O]
  np.testing.assert_array_equal(sd["model.backbone.conv1.weight"], stem.transpose(3, 2, 0, 1))
  assert sd["model.backbone.layer2.0.downsample.0.weight"].shape == (16, 8, 1, 1)
  assert sd["model.encoder_img_feat_input_proj.weight"].shape == (32, 16, 1, 1)
  assert sd["model.imagined_backbone.bn1.weight"].shape == (8,)
  assert sd["model.decoder.layers.0.multihead_attn.out_proj.weight"].shape == (32, 32)


def test_variant_round_trip_is_bit_exact_without_vae_and_imagination():
  cfg = act_config.get_config("tiny", **VARIANT)
  params = _random_params(cfg, 1)
  sd = act_names.to_torch_state_dict(params, cfg)
  assert "model.encoder.norm.weight" in sd  # pre-norm's final encoder LayerNorm
  assert not any(k.startswith(("model.vae_", "model.imagined_")) for k in sd)
  back = act_names.from_torch_state_dict(sd, cfg)
  for (p, x), y in zip(_leaves(params), jax.tree.leaves(nnx.to_pure_dict(back))):
    assert np.array_equal(x, y), jax.tree_util.keystr(p)


def test_bad_state_dict_lists_every_problem_in_one_error(tiny, tmp_path):
  cfg, params = tiny
  sd = act_names.to_torch_state_dict(params, cfg)
  del sd["model.decoder.norm.bias"]
  sd["model.backbone.fc.weight"] = np.zeros((3, 3), np.float32)
  sd["model.action_head.weight"] = np.zeros((6, 32), np.float32)
  path = tmp_path / "bad.npz"
  np.savez(path, **sd)
  with pytest.raises(families.StateDictError) as e:
    convert.import_params(path, FAMILY, cfg)
  msg = str(e.value)
  assert str(path) in msg and "3 problem(s)" in msg
  assert "missing: model.decoder.norm.bias (expected shape (32,))" in msg
  assert "unexpected: model.backbone.fc.weight (shape (3, 3))" in msg
  assert "shape mismatch: model.action_head.weight: got (6, 32), expected (7, 32)" in msg


def test_params_of_another_config_are_refused_before_export(tiny, tmp_path):
  cfg, params = tiny
  tree = nnx.to_pure_dict(params)
  del tree["query_embed"]
  with pytest.raises(families.StateDictError, match="missing: query_embed") as e:
    convert.export_params(tree, FAMILY, act_config.get_config("tiny", text_dim=8),
                          tmp_path / "x.safetensors", preset="tiny")
  assert "shape mismatch: text_proj/kernel: got (16, 32), expected (8, 32)" in str(e.value)
  assert not (tmp_path / "x.safetensors").exists()


# --- the PyTorch module -----------------------------------------------------------------------

# Float32 on both sides; the gap is rounding only: XLA and oneDNN sum convolutions and matmuls in
# different orders, and Flax's norms use E[x^2] - E[x]^2 where torch subtracts the mean first.
# Measured max |diff| ~2e-6 on outputs of size ~1-4 after ~12 normalised layers; 1e-4 leaves
# that a 50x margin, while a layout or semantic error (swapped q/k, GELU variant, a missing
# position table, unmasked padding) moves outputs by 1e-2 or more.
ATOL = RTOL = 1e-4


def _torch_batch(torch, batch):
  return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}


def test_torch_module_reproduces_predict(tiny, exported):
  torch = pytest.importorskip("torch")
  from d4m_jax.act import torch_module  # pylint: disable=import-outside-toplevel

  cfg, params = tiny
  out, _ = exported
  module = torch_module.load_exported(out)  # config from the sidecar
  assert list(module.state_dict()) == [m.upstream for m in act_names.mappings(cfg)]
  batch = act_train.example_batch(cfg, 3, seed=2)
  graphdef = model_lib.init_abstract(cfg)[0]
  want = np.asarray(jax.jit(functools.partial(model_lib.predict, graphdef))(params, batch))
  got = module(_torch_batch(torch, batch)).numpy()
  assert got.shape == (3, cfg.chunk_size, cfg.action_dim) and np.std(want) > 0.1
  np.testing.assert_allclose(got, want, atol=ATOL, rtol=RTOL)
  # The CVAE posterior of the demonstrated chunk (deterministic given the batch).
  ref = jax.jit(lambda p, b: model_lib.apply(graphdef, p, b, rng=jax.random.key(0)))(params, batch)
  tensors = _torch_batch(torch, batch)
  mu, logvar = module.posterior(tensors["proprio"], tensors["actions"], tensors["is_pad"])
  np.testing.assert_allclose(mu.numpy(), np.asarray(ref.mu), atol=ATOL, rtol=RTOL)
  np.testing.assert_allclose(logvar.numpy(), np.asarray(ref.logvar), atol=ATOL, rtol=RTOL)
  with pytest.raises(ValueError, match="no 'imagined'"):
    module({k: v for k, v in tensors.items() if k != "imagined"})


def test_torch_module_reproduces_predict_for_the_variant(tmp_path):
  torch = pytest.importorskip("torch")
  from d4m_jax.act import torch_module  # pylint: disable=import-outside-toplevel

  cfg = act_config.get_config("tiny", **VARIANT)
  params = _random_params(cfg, 3)
  out, pt = tmp_path / "v.safetensors", tmp_path / "v.pt"
  convert.export_params(params, FAMILY, cfg, out, preset="tiny", pt=pt)
  module = torch_module.load_exported(pt)  # the .pt shares the sidecar v.json
  batch = act_train.example_batch(cfg, 2, seed=4, train=False)
  graphdef = model_lib.init_abstract(cfg)[0]
  want = np.asarray(jax.jit(functools.partial(model_lib.predict, graphdef))(params, batch))
  np.testing.assert_allclose(module(_torch_batch(torch, batch)).numpy(), want, atol=ATOL,
                             rtol=RTOL)
  with pytest.raises(ValueError, match="problem") as e:
    torch_module.load_exported(out, config=act_config.get_config("tiny"))
  assert "missing: model.imagined_backbone.conv1.weight" in str(e.value)


def test_checkpoint_round_trip_through_the_entry_point_functions(tiny, exported, tmp_path):
  # experiments.import_weights / experiments.export --model act: file -> checkpoint -> file.
  cfg, _ = tiny
  out, _ = exported
  ckpt = convert.import_to_checkpoint(out, tmp_path / "ckpt", model="act", preset="tiny")
  assert ckpt["num_parameters"] == 46207
  again = tmp_path / "again.safetensors"
  summary = convert.export_checkpoint(tmp_path / "ckpt", again, model="act")
  assert summary["preset"] == "tiny" and summary["weights"] == "params"
  with tensor_files.StateDictFile(out) as a, tensor_files.StateDictFile(again) as b:
    assert a.keys() == b.keys()
    for k in a.keys():
      assert np.array_equal(a.get(k), b.get(k)), k
