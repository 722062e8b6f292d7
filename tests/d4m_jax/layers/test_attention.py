"""Context-parallel attention is exact, and the sharded DiT forward equals the single-device one."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jax.sharding import NamedSharding

from d4m_jax import sharding as shd
from d4m_jax.layers import attention
from d4m_jax.models import dit, dit_config


def _qkv(b=2, s=64, n=4, k=16, seed=0):
  ks = jax.random.split(jax.random.key(seed), 3)
  return [jax.random.normal(kk, (b, s, n, k), jnp.float32) for kk in ks]


def _sharded_attention(mesh, mode, q, k, v, self_attention=True):
  spec = shd.named_sharding((shd.BATCH, shd.LENGTH, shd.ACT_HEADS, None), mesh, shd.DEFAULT_RULES)
  kv_spec = spec if self_attention else NamedSharding(mesh, jax.sharding.PartitionSpec())

  @jax.jit
  def f(q, k, v):
    with shd.use_mesh(mesh):
      return attention.attention(q, k, v, impl="xla", cp_mode=mode, self_attention=self_attention)

  return f(jax.device_put(q, spec), jax.device_put(k, kv_spec), jax.device_put(v, kv_spec))


@pytest.mark.parametrize("mode", ["ulysses", "allgather"])
@pytest.mark.parametrize("mesh_shape", [(1, 2, 4, 1), (2, 1, 2, 2), (1, 1, 8, 1)])
def test_context_parallel_self_attention_equals_full_attention(mode, mesh_shape):
  n_heads = 8 if mesh_shape[2] == 8 else 4
  q, k, v = _qkv(n=n_heads)
  mesh = shd.make_mesh(shd.MeshConfig(*mesh_shape))
  full = attention.dot_product_attention(q, k, v, "xla")
  out = _sharded_attention(mesh, mode, q, k, v)
  # Both paths are float32 softmax attention; only summation order differs.
  np.testing.assert_allclose(np.asarray(out), np.asarray(full), rtol=1e-5, atol=1e-5)
  assert out.sharding.spec[1] == "context"  # the output stays sequence-sharded


def test_cross_attention_under_context_mesh():
  q, _, _ = _qkv()
  _, k, v = _qkv(s=12, seed=1)
  mesh = shd.make_mesh(shd.MeshConfig(1, 2, 4, 1))
  out = _sharded_attention(mesh, "ulysses", q, k, v, self_attention=False)
  np.testing.assert_allclose(out, attention.dot_product_attention(q, k, v, "xla"), rtol=1e-5, atol=1e-5)


def test_ulysses_needs_heads_divisible_by_context():
  q, k, v = _qkv(n=3)
  mesh = shd.make_mesh(shd.MeshConfig(1, 2, 4, 1))
  with pytest.raises(ValueError, match="allgather"):
    _sharded_attention(mesh, "ulysses", q, k, v)
  # The all-gather mode takes any head count.
  out = _sharded_attention(mesh, "allgather", q, k, v)
  np.testing.assert_allclose(out, attention.dot_product_attention(q, k, v, "xla"), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("mode", ["ulysses", "allgather"])
def test_sharded_dit_forward_equals_single_device(mode):
  cfg = dit_config.tiny_config(dtype="float32", context_parallel=mode)
  graphdef, params = nnx.split(dit.DiT(cfg, rngs=nnx.Rngs(0)))
  params = jax.tree.map(lambda a: a + 0.05 * jax.random.normal(jax.random.key(2), a.shape), params)
  b, t, h, w = 4, 4, 8, 8
  ks = jax.random.split(jax.random.key(0), 3)
  x = jax.random.normal(ks[0], (b, t, h, w, 16))
  ts = jax.random.uniform(ks[1], (b, t))
  text = jax.random.normal(ks[2], (b, 6, 32))
  cm = jnp.zeros((b, t)).at[:, 0].set(1.0)
  ref = jax.jit(dit.apply, static_argnums=0)(graphdef, params, x, ts, text, cm)

  mesh = shd.make_mesh(shd.MeshConfig(data=2, fsdp=2, context=2))
  abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), params)
  p_shard = shd.tree_shardings(abstract, nnx.get_partition_spec(params), mesh, shd.DEFAULT_RULES)
  params_sh = jax.device_put(params, p_shard)
  x_sh = jax.device_put(x, shd.named_sharding((shd.BATCH, shd.TIME), mesh, shd.DEFAULT_RULES))

  @functools.partial(jax.jit, static_argnums=0)
  def fwd(graphdef, params, x, ts, text, cm):
    with shd.use_mesh(mesh):
      return dit.apply(graphdef, params, x, ts, text, cm)

  out = fwd(graphdef, params_sh, x_sh, ts, text, cm)
  np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=2e-4, atol=2e-4)
  # Parameters really are sharded: a block kernel's D axis is split over fsdp x context.
  assert params_sh["blocks"]["mlp"]["layer1"]["kernel"].sharding.spec[1] == ("fsdp", "context")
