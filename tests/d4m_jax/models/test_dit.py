"""Structure, initialisation, scan/remat equivalence and feature outputs of the DiT."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from d4m_jax.export import upstream_names
from d4m_jax.layers import embeddings
from d4m_jax.models import dit, dit_config


def _spec_table_2b():
  """cosmos_dit.md section 2, 2B column, transcribed by hand: upstream key -> torch shape."""
  d, l = 2048, 28
  table = {
    "x_embedder.proj.1.weight": (d, 72),
    "t_embedder.1.linear_1.weight": (d, d),
    "t_embedder.1.linear_2.weight": (3 * d, d),
    "t_embedding_norm.weight": (d,),
    "final_layer.linear.weight": (64, d),
    "final_layer.adaln_modulation.1.weight": (256, d),
    "final_layer.adaln_modulation.2.weight": (2 * d, 256),
  }
  for i in range(l):
    b = f"blocks.{i}"
    for p in "qkv":
      table[f"{b}.self_attn.{p}_proj.weight"] = (d, d)
    table[f"{b}.self_attn.q_norm.weight"] = (128,)
    table[f"{b}.self_attn.k_norm.weight"] = (128,)
    table[f"{b}.self_attn.output_proj.weight"] = (d, d)
    table[f"{b}.cross_attn.q_proj.weight"] = (d, d)
    table[f"{b}.cross_attn.k_proj.weight"] = (d, 1024)
    table[f"{b}.cross_attn.v_proj.weight"] = (d, 1024)
    table[f"{b}.cross_attn.q_norm.weight"] = (128,)
    table[f"{b}.cross_attn.k_norm.weight"] = (128,)
    table[f"{b}.cross_attn.output_proj.weight"] = (d, d)
    table[f"{b}.mlp.layer1.weight"] = (4 * d, d)
    table[f"{b}.mlp.layer2.weight"] = (d, 4 * d)
    for sub in ("self_attn", "cross_attn", "mlp"):
      table[f"{b}.adaln_modulation_{sub}.1.weight"] = (256, d)
      table[f"{b}.adaln_modulation_{sub}.2.weight"] = (3 * d, 256)
  return table


def test_upstream_names_and_shapes_of_2b_equal_spec_table():
  cfg = dit_config.get_preset("cosmos_2b")
  mappings = upstream_names.dit_mappings(cfg)
  assert {m.upstream: m.upstream_shape for m in mappings} == _spec_table_2b()
  assert len(mappings) == len(_spec_table_2b())  # no duplicates
  # And our abstract parameters really have those shapes (transposed, stacked).
  _, abstract = dit.init_abstract(cfg)
  for m in mappings:
    leaf = upstream_names._get(abstract, m.path)
    shape = tuple(leaf.shape[1:] if m.layer is not None else leaf.shape)
    assert (shape[::-1] if m.transpose else shape) == m.upstream_shape, m.upstream


@pytest.mark.parametrize(
  "preset,count",
  [
    ("cosmos_2b", 1_956_413_440),
    ("cosmos_14b", 14_265_285_632),
    ("cosmos_2b_t2i", 1_956_405_248),
    ("cosmos_0p6b_t2i", 597_536_000),
  ],
)
def test_parameter_counts_match_spec(preset, count):
  _, abstract = dit.init_abstract(dit_config.get_preset(preset))  # eval_shape: nothing allocated
  assert dit.param_count(abstract) == count


@pytest.mark.parametrize(
  "preset,theta_hw,theta_t",
  [
    ("cosmos_2b", 31694.02, 10000.0),
    ("cosmos_14b", 20705.30, 8261.30),
    ("cosmos_2b_t2i", 42870.94, 10000.0),
    ("cosmos_0p6b_t2i", 46661.16, 10000.0),
  ],
)
def test_rope_theta_table(preset, theta_hw, theta_t):
  cfg = dit_config.get_preset(preset)
  dim_t, dim_h, _ = embeddings.rope_axis_dims(cfg.head_dim)
  assert embeddings.rope_theta(dim_h, cfg.rope_h_extrapolation_ratio) == pytest.approx(theta_hw, abs=0.01)
  assert embeddings.rope_theta(dim_t, cfg.rope_t_extrapolation_ratio) == pytest.approx(theta_t, abs=0.01)


def test_rope_angles_at_positions_equal_spec_formula():
  # d = 128: dim_t 44, dim_h = dim_w = 42; angle layout [t22, h21, w21] x 2 (cosmos_dit.md 3.1).
  t, h, w, k = 5, 7, 9, 128
  ang = np.asarray(embeddings.rope_angles(t, h, w, k, (1.0, 3.0, 3.0)))
  theta_t = 10000.0
  theta_s = 10000.0 * 3.0 ** (42 / 40)
  for (ti, hi, wi) in [(0, 0, 0), (2, 3, 5), (4, 6, 8)]:
    row = ang[(ti * h + hi) * w + wi]
    for j in range(22):
      assert row[j] == pytest.approx(ti / theta_t ** (2 * j / 44), rel=1e-5, abs=1e-6)
    for j in range(21):
      assert row[22 + j] == pytest.approx(hi / theta_s ** (2 * j / 42), rel=1e-5, abs=1e-6)
      assert row[43 + j] == pytest.approx(wi / theta_s ** (2 * j / 42), rel=1e-5, abs=1e-6)
    np.testing.assert_array_equal(row[:64], row[64:])


def test_timestep_sinusoid_is_cos_first():
  emb = np.asarray(embeddings.timestep_sinusoid(jnp.array([[0.5]]), 8, jnp.float32))[0, 0]
  freqs = np.exp(-math.log(10000.0) * np.arange(4) / 4)
  np.testing.assert_allclose(emb, np.concatenate([np.cos(0.5 * freqs), np.sin(0.5 * freqs)]), rtol=1e-6)


def test_initialisation_follows_upstream():
  cfg = dit_config.tiny_config(model_channels=128, adaln_lora_dim=32)
  params = nnx.state(dit.DiT(cfg, rngs=nnx.Rngs(3)), nnx.Param)
  for m in upstream_names.dit_mappings(cfg):
    value = np.asarray(upstream_names._get(params, m.path))
    value = value[m.layer] if m.layer is not None else value
    if m.path[-2] == "lora_up":
      assert not value.any(), f"{m.upstream} must start at zero"
    elif m.path[-1] == "scale":
      np.testing.assert_array_equal(value, 1.0)
    else:
      sigma = 1.0 / math.sqrt(value.shape[0])  # fan_in of a Flax [in, out] kernel
      assert np.abs(value).max() <= 3 * sigma + 1e-7, m.upstream
      # Truncation at 3 sigma shrinks the std by ~1.3%; 20% covers sampling noise of small kernels.
      assert value.std() == pytest.approx(sigma * 0.9866, rel=0.2), m.upstream


def _inputs(cfg, b=2, t=4, h=8, w=8, seed=0):
  ks = jax.random.split(jax.random.key(seed), 3)
  x = jax.random.normal(ks[0], (b, t, h, w, cfg.in_channels))
  ts = jax.random.uniform(ks[1], (b, t))
  text = jax.random.normal(ks[2], (b, 6, cfg.crossattn_emb_channels))
  cm = jnp.zeros((b, t)).at[:, 0].set(1.0)
  return x, ts, text, cm


def _randomised_tiny(**overrides):
  cfg = dit_config.tiny_config(**overrides)
  graphdef, params = nnx.split(dit.DiT(cfg, rngs=nnx.Rngs(0)))
  # Non-zero LoRA up-projections so the modulation paths matter.
  params = jax.tree.map(lambda a: a + 0.05 * jax.random.normal(jax.random.key(7), a.shape), params)
  return cfg, graphdef, params


def test_scan_equals_unrolled_and_remat_keeps_gradients():
  cfg, graphdef, params = _randomised_tiny(dtype="float32")
  args = _inputs(cfg)

  def loss(params, graphdef):
    return jnp.mean(dit.apply(graphdef, params, *args).astype(jnp.float32) ** 2)

  results = {}
  policies = ("none", "full", "dots", "save_attention", "save_attention_qkv_residual",
              "save_attention_mlp")
  cases = [(True, r) for r in policies] + [(False, "none"), (False, "full")]
  for scan, remat in cases:
    model = nnx.merge(graphdef, params)
    model.cfg = cfg.replace(scan_blocks=scan, remat_policy=remat)
    g, p = nnx.split(model)
    results[(scan, remat)] = jax.jit(jax.value_and_grad(loss), static_argnums=1)(p, g)
  ref_val, ref_grad = results[(True, "none")]
  for key, (val, grad) in results.items():
    np.testing.assert_allclose(val, ref_val, rtol=1e-5, err_msg=str(key))
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6), grad, ref_grad)


def test_features_are_intermediate_block_outputs():
  cfg, graphdef, params = _randomised_tiny(num_blocks=3, dtype="float32")
  args = _inputs(cfg)
  out, feats = dit.apply(graphdef, params, *args, feature_indices=(2, 0))
  np.testing.assert_allclose(out, dit.apply(graphdef, params, *args), rtol=1e-6)
  # Block 0's output equals the last block of a 1-block net with block 0's parameters.
  one = cfg.replace(num_blocks=1)
  params1 = jax.tree.map(lambda a: a, params)
  params1["blocks"] = jax.tree.map(lambda a: a[:1], params["blocks"])
  g1, _ = dit.init_abstract(one)
  _, f1 = dit.apply(g1, params1, *args, feature_indices=(0,))
  np.testing.assert_allclose(feats[1], f1[0], rtol=1e-5, atol=1e-6)
  assert feats[0].shape == (2, 4, 4, 4, cfg.model_channels)
  with pytest.raises(ValueError, match="feature index 3"):
    dit.apply(graphdef, params, *args, feature_indices=(3,))


def test_text2image_variant_has_no_condition_channel():
  cfg = dit_config.tiny_config(condition_mask_channel=False)
  graphdef, params = nnx.split(dit.DiT(cfg, rngs=nnx.Rngs(0)))
  assert params["x_embedder"]["kernel"].shape == (17 * 4, cfg.model_channels)
  x, ts, text, _ = _inputs(cfg, t=1)
  assert dit.apply(graphdef, params, x, ts, text).shape == x.shape


def test_condition_mask_changes_output():
  cfg, graphdef, params = _randomised_tiny()
  x, ts, text, cm = _inputs(cfg)
  a = dit.apply(graphdef, params, x, ts, text, cm).astype(jnp.float32)
  b = dit.apply(graphdef, params, x, ts, text, jnp.zeros_like(cm)).astype(jnp.float32)
  assert float(jnp.abs(a - b).max()) > 1e-3


@pytest.mark.parametrize(
  "bad,match",
  [
    (dict(x=(2, 4, 8, 8, 15)), "15 channels"),
    (dict(x=(2, 4, 7, 8, 16)), "not divisible by patch"),
    (dict(ts=(2, 3)), "timesteps shape"),
    (dict(text=(2, 6, 31)), "text embeddings shape"),
  ],
)
def test_bad_input_shapes_raise_clear_errors(bad, match):
  cfg = dit_config.tiny_config()
  graphdef, params = nnx.split(dit.DiT(cfg, rngs=nnx.Rngs(0)))
  x = jnp.zeros(bad.get("x", (2, 4, 8, 8, 16)))
  ts = jnp.zeros(bad.get("ts", (2, 4)))
  text = jnp.zeros(bad.get("text", (2, 6, 32)))
  with pytest.raises(ValueError, match=match):
    dit.apply(graphdef, params, x, ts, text)


def test_unknown_preset_lists_known_ones():
  with pytest.raises(KeyError, match="cosmos_2b"):
    dit_config.get_preset("cosmos_3b")
