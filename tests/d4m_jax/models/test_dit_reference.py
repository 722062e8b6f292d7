"""Golden test: our DiT against an independent float64 NumPy transcription of the spec.

The reference below works in the upstream PyTorch layout ([B, C, T, H, W] tensors, [out, in]
weights keyed by upstream names) and follows cosmos_dit.md sections 3-3.1 line by line, so it
checks the flattening orders, the modulation layout, RoPE, the unmasked cross-attention and the
final layer together. Our model runs in float32 here; the tolerance (2e-4 relative to the output
scale) covers float32 rounding over two blocks, while any layout error gives O(1) differences.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from d4m_jax.export import upstream_names
from d4m_jax.models import dit, dit_config


def _rms(x, w, eps=1e-6):
  return x / np.sqrt(np.mean(x * x, -1, keepdims=True) + eps) * w


def _ln(x, eps=1e-6):
  m = x.mean(-1, keepdims=True)
  return (x - m) / np.sqrt(((x - m) ** 2).mean(-1, keepdims=True) + eps)


def _silu(x):
  return x / (1 + np.exp(-x))


def _gelu(x):
  return 0.5 * x * (1 + np.vectorize(math.erf)(x / math.sqrt(2)))


def _rope_table(t, h, w, k, ratios):
  dh = (k // 6) * 2
  dims = (k - 2 * dh, dh, dh)
  freqs = [
    1.0 / (10000.0 * r ** (d / (d - 2))) ** (np.arange(0, d, 2) / d) for d, r in zip(dims, ratios)
  ]
  out = np.zeros((t * h * w, k))
  for i in range(t):
    for j in range(h):
      for l in range(w):
        half = np.concatenate([i * freqs[0], j * freqs[1], l * freqs[2]])
        out[(i * h + j) * w + l] = np.concatenate([half, half])
  return out


def _rope(x, ang):  # x [B, S, N, K]
  k = x.shape[-1]
  x1, x2 = x[..., : k // 2], x[..., k // 2 :]
  rot = np.concatenate([-x2, x1], -1)
  return x * np.cos(ang)[None, :, None] + rot * np.sin(ang)[None, :, None]


def _attn(sd, pre, x, ctx, n, rope):
  b, s, d = x.shape
  k_dim = d // n
  q = (x @ sd[f"{pre}.q_proj.weight"].T).reshape(b, s, n, k_dim)
  k = (ctx @ sd[f"{pre}.k_proj.weight"].T).reshape(b, ctx.shape[1], n, k_dim)
  v = (ctx @ sd[f"{pre}.v_proj.weight"].T).reshape(b, ctx.shape[1], n, k_dim)
  q, k = _rms(q, sd[f"{pre}.q_norm.weight"]), _rms(k, sd[f"{pre}.k_norm.weight"])
  if rope is not None:
    q, k = _rope(q, rope), _rope(k, rope)
  logits = np.einsum("bsnk,bxnk->bnsx", q, k) / math.sqrt(k_dim)
  p = np.exp(logits - logits.max(-1, keepdims=True))
  p /= p.sum(-1, keepdims=True)
  o = np.einsum("bnsx,bxnk->bsnk", p, v).reshape(b, s, d)
  return o @ sd[f"{pre}.output_proj.weight"].T


def reference_forward(sd, cfg, x, ts, text, cond):
  """x [B, C, T, H, W] (torch layout), ts [B, T], text [B, X, E], cond [B, T]."""
  b, c, t, h, w = x.shape
  d, n, p = cfg.model_channels, cfg.num_heads, cfg.patch_spatial
  cm = np.broadcast_to(cond[:, None, :, None, None], (b, 1, t, h, w))
  xin = np.concatenate([x, cm, np.zeros((b, 1, t, h, w))], axis=1)
  cin = xin.shape[1]
  # b c (t r) (h m) (w n) -> b t h w (c r m n)
  tok = xin.reshape(b, cin, t, 1, h // p, p, w // p, p).transpose(0, 2, 4, 6, 1, 3, 5, 7)
  tok = tok.reshape(b, t, h // p, w // p, cin * p * p) @ sd["x_embedder.proj.1.weight"].T
  hh, ww = h // p, w // p
  half = d // 2
  emb = ts[..., None] * np.exp(-math.log(10000.0) * np.arange(half) / half)
  sincos = np.concatenate([np.cos(emb), np.sin(emb)], -1)
  lora = _silu(sincos @ sd["t_embedder.1.linear_1.weight"].T) @ sd["t_embedder.1.linear_2.weight"].T
  temb = _rms(sincos, sd["t_embedding_norm.weight"])
  rope = _rope_table(t, hh, ww, d // n, (1.0, 3.0, 3.0))
  xs = tok.reshape(b, t, hh * ww, d)

  def mod(pre, chunks):
    m = (_silu(temb) @ sd[f"{pre}.1.weight"].T) @ sd[f"{pre}.2.weight"].T + lora[..., : chunks * d]
    return [m[..., i * d : (i + 1) * d][:, :, None, :] for i in range(chunks)]

  for i in range(cfg.num_blocks):
    bp = f"blocks.{i}"
    for sub in ("self_attn", "cross_attn", "mlp"):
      shift, scale, gate = mod(f"{bp}.adaln_modulation_{sub}", 3)
      hmod = (_ln(xs) * (1 + scale) + shift).reshape(b, t * hh * ww, d)
      if sub == "self_attn":
        o = _attn(sd, f"{bp}.self_attn", hmod, hmod, n, rope)
      elif sub == "cross_attn":
        o = _attn(sd, f"{bp}.cross_attn", hmod, text, n, None)
      else:
        o = _gelu(hmod @ sd[f"{bp}.mlp.layer1.weight"].T) @ sd[f"{bp}.mlp.layer2.weight"].T
      xs = xs + gate * o.reshape(b, t, hh * ww, d)
  shift, scale = mod("final_layer.adaln_modulation", 2)
  out = (_ln(xs) * (1 + scale) + shift) @ sd["final_layer.linear.weight"].T  # [b, t, hw, 64]
  # B T H W (p1 p2 t C) -> B C (T t) (H p1) (W p2)
  out = out.reshape(b, t, hh, ww, p, p, 1, cfg.out_channels).transpose(0, 7, 1, 6, 2, 4, 3, 5)
  return out.reshape(b, cfg.out_channels, t, h, w)


def test_forward_matches_float64_reference():
  cfg = dit_config.tiny_config(dtype="float32", rope_h_extrapolation_ratio=3.0,
                               rope_w_extrapolation_ratio=3.0)
  graphdef, params = nnx.split(dit.DiT(cfg, rngs=nnx.Rngs(0)))
  # Randomise every parameter (the zero-initialised LoRA up-projections too) so every path counts.
  def randomise(path, leaf):
    key = jax.random.fold_in(jax.random.key(1), hash(jax.tree_util.keystr(path)) % (2**31))
    noise = 0.3 * jax.random.normal(key, leaf.shape, leaf.dtype)
    is_norm = "scale" in jax.tree_util.keystr(path)
    return noise + 1.0 if is_norm else noise

  params = jax.tree_util.tree_map_with_path(randomise, params)
  sd = {k[len("net."):]: v.astype(np.float64) for k, v in upstream_names.to_upstream(params, cfg).items()}

  rng = np.random.default_rng(0)
  b, t, h, w = 2, 3, 4, 6
  x = rng.normal(size=(b, t, h, w, 16))
  ts = rng.uniform(0.01, 0.99, size=(b, t))
  text = rng.normal(size=(b, 5, cfg.crossattn_emb_channels))
  text[:, 3:] = 0.0  # zero-padded prompt tokens: they must still take softmax mass
  cond = np.zeros((b, t))
  cond[:, 0] = 1.0
  ours = dit.apply(graphdef, params, jnp.asarray(x, jnp.float32), jnp.asarray(ts, jnp.float32),
                   jnp.asarray(text, jnp.float32), jnp.asarray(cond, jnp.float32))
  ref = reference_forward(sd, cfg, x.transpose(0, 4, 1, 2, 3), ts, text, cond).transpose(0, 2, 3, 4, 1)
  err = np.abs(np.asarray(ours, np.float64) - ref).max() / np.abs(ref).max()
  assert err < 2e-4, err

  # Masking the zero text tokens (what upstream does NOT do) must change the result, so the
  # reference above really exercises the unmasked behaviour.
  ref_trimmed = reference_forward(sd, cfg, x.transpose(0, 4, 1, 2, 3), ts, text[:, :3], cond)
  assert np.abs(ref_trimmed.transpose(0, 2, 3, 4, 1) - ref).max() / np.abs(ref).max() > 1e-3
