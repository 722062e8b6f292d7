"""Upstream Wan2.1 VAE names and shapes, the state-dict importer, and saved tokenizers."""

import json
import math

import jax
import numpy as np
import pytest
from flax import nnx

from d4m_jax.tokenizer import config as tok_config
from d4m_jax.tokenizer import saved, upstream_names, vae

# The released Wan2.1_VAE.pth holds 194 tensors with 126,892,531 values, 73,295,331 of them in
# ``decoder.*`` (figures published with several independent ports of the file).
WAN21_TENSORS = 194
WAN21_PARAMS = 126_892_531
WAN21_DECODER_PARAMS = 73_295_331


def test_wan21_parameter_count_via_eval_shape():
  cfg = tok_config.get_preset("wan2.1")
  _, abstract = vae.init_abstract(cfg)  # nnx.eval_shape: nothing is allocated
  leaves = jax.tree.leaves(abstract)
  assert len(leaves) == WAN21_TENSORS
  assert vae.param_count(abstract) == WAN21_PARAMS
  assert tok_config.upstream_param_count(cfg) == WAN21_PARAMS  # from the module structure
  mappings = upstream_names.mappings(cfg)
  assert len(mappings) == WAN21_TENSORS
  decoder = sum(math.prod(m.upstream_shape) for m in mappings if m.upstream.startswith("decoder."))
  assert decoder == WAN21_DECODER_PARAMS


@pytest.mark.parametrize("key,shape", [
  ("encoder.conv1.weight", (96, 3, 3, 3, 3)),
  ("encoder.downsamples.0.residual.0.gamma", (96, 1, 1, 1)),
  ("encoder.downsamples.2.resample.1.weight", (96, 96, 3, 3)),  # level 0: downsample2d
  ("encoder.downsamples.3.shortcut.weight", (192, 96, 1, 1, 1)),
  ("encoder.downsamples.5.time_conv.weight", (192, 192, 3, 1, 1)),  # level 1: downsample3d
  ("encoder.middle.1.norm.gamma", (384, 1, 1)),
  ("encoder.middle.1.to_qkv.weight", (1152, 384, 1, 1)),
  ("encoder.head.2.weight", (32, 384, 3, 3, 3)),
  ("conv1.weight", (32, 32, 1, 1, 1)),
  ("conv2.weight", (16, 16, 1, 1, 1)),
  ("decoder.conv1.weight", (384, 16, 3, 3, 3)),
  ("decoder.upsamples.3.time_conv.weight", (768, 384, 3, 1, 1)),  # level 0: upsample3d
  ("decoder.upsamples.3.resample.1.weight", (192, 384, 3, 3)),
  ("decoder.upsamples.4.residual.0.gamma", (192, 1, 1, 1)),  # halved width after upsampling
  ("decoder.upsamples.11.resample.1.weight", (96, 192, 3, 3)),  # level 2: upsample2d
  ("decoder.head.2.weight", (3, 96, 3, 3, 3)),
])
def test_wan21_upstream_names_and_shapes(key, shape):
  table = {m.upstream: m.upstream_shape for m in upstream_names.mappings(
    tok_config.get_preset("wan2.1"))}
  assert table[key] == shape
  assert "decoder.upsamples.11.time_conv.weight" not in table  # upsample2d has no time conv


def _random_state_dict(cfg, seed=0):
  rng = np.random.default_rng(seed)
  return {m.upstream: rng.standard_normal(m.upstream_shape).astype(np.float32)
          for m in upstream_names.mappings(cfg)}


def test_importer_round_trip_and_layout(small_cfg):
  sd = _random_state_dict(small_cfg)
  params = upstream_names.from_torch_state_dict(sd, small_cfg)
  back = upstream_names.to_torch_state_dict(params, small_cfg)
  assert list(back) == list(sd)
  for k in sd:
    np.testing.assert_array_equal(back[k], sd[k], err_msg=k)
  tree = nnx.to_pure_dict(params)
  # Conv3d [O, I, kT, kH, kW] -> kernel [kT, kH, kW, I, O]; 1x1 Conv2d [O, I, 1, 1] -> [I, O].
  w = sd["encoder.conv1.weight"]
  assert tree["encoder"]["conv1"]["kernel"][2, 0, 1, 2, 3] == w[3, 2, 2, 0, 1]
  q = sd["encoder.middle.1.to_qkv.weight"]
  assert tree["encoder"]["middle"][1]["to_qkv_kernel"][5, 7] == q[7, 5, 0, 0]
  g = sd["decoder.head.0.gamma"]
  np.testing.assert_array_equal(tree["decoder"]["head_norm"]["gamma"], g.reshape(-1))


def test_imported_params_run(small_cfg, random_video):
  params = upstream_names.from_torch_state_dict(_random_state_dict(small_cfg, 1), small_cfg)
  graphdef, _ = vae.init_abstract(small_cfg)
  z = jax.jit(lambda p, v: vae.encode(graphdef, p, v))(params, random_video((2, 5, 16, 16, 3), 0))
  assert z.shape == (2, 2, 2, 2, 16) and np.all(np.isfinite(z))


def test_importer_lists_every_problem_together(small_cfg):
  sd = {f"vae.{k}": v for k, v in _random_state_dict(small_cfg).items()}
  del sd["vae.decoder.head.2.bias"]
  sd["vae.encoder.extra.weight"] = np.zeros((2,), np.float32)
  sd["vae.conv2.weight"] = np.zeros((16, 16, 3, 1, 1), np.float32)
  sd["text_encoder.w"] = np.zeros((1,), np.float32)
  with pytest.raises(upstream_names.StateDictError) as e:
    upstream_names.from_torch_state_dict(sd, small_cfg, prefix="vae.")
  msg = str(e.value)
  assert "4 problem(s)" in msg
  assert "missing: vae.decoder.head.2.bias (expected shape (3,))" in msg
  assert "unexpected: vae.encoder.extra.weight (shape (2,))" in msg
  assert "unexpected: text_encoder.w (no 'vae.' prefix)" in msg
  assert ("shape mismatch: vae.conv2.weight: got (16, 16, 3, 1, 1), expected (16, 16, 1, 1, 1)"
          in msg)


def test_prefixed_state_dict_imports(small_cfg):
  sd = _random_state_dict(small_cfg, 2)
  params = upstream_names.from_torch_state_dict({f"vae.{k}": v for k, v in sd.items()},
                                                small_cfg, prefix="vae.")
  back = upstream_names.to_torch_state_dict(params, small_cfg)
  np.testing.assert_array_equal(back["decoder.conv1.weight"], sd["decoder.conv1.weight"])


def test_load_state_dict_formats(tmp_path, small_cfg):
  sd = _random_state_dict(small_cfg, 3)
  np.savez(tmp_path / "sd.npz", **sd)
  loaded = upstream_names.load_state_dict(tmp_path / "sd.npz")
  np.testing.assert_array_equal(loaded["conv1.bias"], sd["conv1.bias"])
  with pytest.raises(ValueError, match="unsupported state-dict file"):
    (tmp_path / "sd.bin").write_bytes(b"")
    upstream_names.load_state_dict(tmp_path / "sd.bin")


def test_saved_tokenizer_round_trip(tmp_path, small_vae, small_cfg, random_video):
  graphdef, params = small_vae
  cfg = small_cfg.replace(latent_mean=tuple(np.linspace(-1, 1, 16)), latent_std=(2.0,) * 16)
  out = saved.save_tokenizer(tmp_path / "tok", params, cfg)
  assert saved.is_saved(out)
  assert not [f for f in (tmp_path / "tok").iterdir() if f.name.startswith(".")]  # no temp left
  graphdef2, params2, cfg2 = saved.load_tokenizer(out)
  assert cfg2 == cfg
  for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(params2)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  video = random_video((2, 5, 16, 16, 3), 4)
  z = jax.jit(lambda p, v: vae.encode(graphdef2, p, v))(params2, video)
  z_ref = jax.jit(lambda p, v: vae.encode(graphdef, p, v))(params, video)
  # Same weights, but the saved statistics (not the fixture's identity ones) normalise z.
  np.testing.assert_allclose(np.asarray(z) * 2.0 + np.linspace(-1, 1, 16),
                             np.asarray(vae.denormalize_latent(z_ref, small_cfg)), atol=1e-5)


def test_saved_tokenizer_errors(tmp_path, small_vae, small_cfg):
  with pytest.raises(FileNotFoundError, match="no saved tokenizer config"):
    saved.load_tokenizer(tmp_path)
  out = saved.save_tokenizer(tmp_path, small_vae[1], small_cfg)
  path = tmp_path / saved.CONFIG_FILE
  payload = json.loads(path.read_text())
  payload["config"]["bogus"] = 1
  del payload["config"]["z_dim"]
  path.write_text(json.dumps(payload))
  with pytest.raises(ValueError, match=r"unknown \['bogus'\], missing \['z_dim'\]"):
    saved.load_tokenizer(out)
  # Weights of another config: the importer names the mismatching tensors.
  saved.save_tokenizer(tmp_path, small_vae[1], small_cfg)
  wider = small_cfg.replace(base_dim=8)
  path.write_text(json.dumps({"format": saved.FORMAT, "config": saved.config_to_dict(wider)}))
  with pytest.raises(upstream_names.StateDictError, match="shape mismatch: encoder.conv1.weight"):
    saved.load_tokenizer(tmp_path)
