"""The memory planner against ``compiled.memory_analysis()`` of the real jitted train step.

The step is compiled (not run) for the fp32 tiny DiT on the 8 fake CPU devices with a mesh
that splits both batch and time (fsdp 2 x context 4), at 2 and 4 blocks. Three checks:

* state: parameters + AdamW moments + EMA + the input batch are the program's argument bytes;
* saved activations: adding 2 blocks adds exactly 2 x (one block's saved activations + its
  fp32 gradient) to the temporaries (the scan stacks one residual set per block);
* total temporaries: gradients + saved activations + the working-set estimate against XLA's
  temp size, within the tolerance stated in the test.

fp32 compute because XLA-CPU upcasts bf16 arithmetic to fp32 around its kernels, which would
blur the saved-tensor dtype; the planner counts the compute dtype's itemsize either way.
"""

import jax
import numpy as np
import pytest

from d4m_jax import sharding as shd
from d4m_jax.models import dit, dit_config
from d4m_jax.training import ema as ema_lib
from d4m_jax.training import memory_plan as mp
from d4m_jax.training import optimizer as optim_lib
from d4m_jax.training import train_state as ts_lib
from d4m_jax.training import train_step as step_lib
from d4m_jax.training import world_model_loss as wml
from experiments import plan as plan_cli
from experiments.configs import presets_scale

MESH = {"fsdp": 2, "context": 4}
WORKLOAD = mp.Workload(batch=2, frames=8, height=16, width=16, text_tokens=8)


def _compile(cfg, mesh_shape, workload, mu_dtype=None):
  """``memory_analysis()`` of the compiled (never executed) world-model train step."""
  graphdef, _ = dit.init_abstract(cfg)
  tx = optim_lib.make_optimizer(optim_lib.OptimConfig(mu_dtype=mu_dtype))
  init_fn = ts_lib.make_init_fn(lambda r: dit.DiT(cfg, rngs=r), tx, use_ema=True)
  loss_cfg = wml.WorldModelLossConfig()
  loss_fn = lambda p, b, r: wml.world_model_loss(p, graphdef, b, r, loss_cfg)
  step = step_lib.make_train_step(loss_fn, tx, ema_lib.ema_gamma(0.1))
  mesh = shd.make_mesh(shd.MeshConfig(**mesh_shape))
  abstract = jax.eval_shape(init_fn, jax.random.key(0))
  shardings = ts_lib.state_shardings(abstract, tx, mesh, shd.DEFAULT_RULES)
  abstract = jax.tree.map(
    lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shardings
  )
  w = workload
  shapes = {
    "latent": (w.batch, w.frames, w.height, w.width, cfg.in_channels),
    "text": (w.batch, w.text_tokens, cfg.crossattn_emb_channels),
  }
  bs = step_lib.batch_sharding({"latent": (shd.BATCH, shd.TIME)}, mesh, shd.DEFAULT_RULES, shapes)
  batch = {k: jax.ShapeDtypeStruct(s, np.float32, sharding=bs[k]) for k, s in shapes.items()}
  jitted = step_lib.jit_train_step(step, shardings, bs, mesh, shd.DEFAULT_RULES)
  return jitted.lower(abstract, batch, jax.random.key(1)).compile().memory_analysis()


def _cfg(blocks, remat):
  return dit_config.tiny_config(num_blocks=blocks, remat_policy=remat, dtype="float32")


@pytest.fixture(scope="module")
def compiled():
  """{(blocks, remat): (memory analysis, plan)} for the configurations the tests compare."""
  out = {}
  for remat in ("full", "save_attention_mlp"):
    for blocks in (2, 4):
      cfg = _cfg(blocks, remat)
      plan = mp.plan_memory(cfg, MESH, WORKLOAD, attention_impl="xla")
      out[blocks, remat] = (_compile(cfg, MESH, WORKLOAD), plan)
  return out


@pytest.mark.slow
def test_state_bytes_equal_compiled_arguments(compiled):
  for (blocks, remat), (mem, plan) in compiled.items():
    batch = mp.batch_bytes(WORKLOAD, _cfg(blocks, remat), MESH)
    # Exact: the same shapes, dtypes and shardings; the only other argument is the PRNG key,
    # which XLA-CPU reports as 0-16 bytes.
    assert 0 <= mem.argument_size_in_bytes - (plan.state + batch) <= 16, (blocks, remat)
    # The donated state is updated in place: everything but the batch and key is aliased.
    assert abs(mem.alias_size_in_bytes - plan.state) <= 16, (blocks, remat)


@pytest.mark.slow
def test_saved_activations_per_block_match_compiled(compiled):
  for remat in ("full", "save_attention_mlp"):
    (mem2, plan2), (mem4, plan4) = compiled[2, remat], compiled[4, remat]
    measured = mem4.temp_size_in_bytes - mem2.temp_size_in_bytes
    predicted = (plan4.grads - plan2.grads) + 2 * plan4.per_block_saved
    # Measured exact on jax 0.10.2 (XLA-CPU); 1% leaves room for buffer alignment.
    assert measured == pytest.approx(predicted, rel=0.01), (remat, measured, predicted)
  # The MLP hidden [B, S, 4D] costs 4 block inputs on top of input + 2 attention outputs.
  mlp, full = compiled[2, "save_attention_mlp"][1], compiled[2, "full"][1]
  assert mlp.per_block_saved == 7 * full.per_block_saved


@pytest.mark.slow
def test_total_temporaries_within_tolerance(compiled):
  for key, (mem, plan) in compiled.items():
    # XLA-CPU updates the optimizer state in place: its temporaries are the backward phase.
    assert plan.backward_phase > plan.optimizer_phase
    ratio = plan.temporaries / mem.temp_size_in_bytes
    # The working set (one block's transient peak) is an estimate of what XLA keeps live at
    # once; on these configs the attention scores dominate it and XLA's buffer reuse puts the
    # true peak within 25% of the count.
    assert 0.75 < ratio < 1.25, (key, plan.temporaries, mem.temp_size_in_bytes)


def test_plan_shards_state_and_activations():
  cfg = dit_config.get_preset("cosmos_14b", remat_policy="save_attention")
  w = mp.Workload(batch=16)
  cp2 = mp.plan_memory(cfg, mp.mesh_for(32, context=2), w)
  cp8 = mp.plan_memory(cfg, mp.mesh_for(32, context=8), mp.Workload(batch=4))
  # FSDP shards every parameter over fsdp x context = 32 ways; leaves whose dims 32 does not
  # divide (norm scales, the 72-wide patch embedding) stay replicated: < 0.1% extra.
  assert cp2.params == pytest.approx(cp2.num_params * 4 / 32, rel=1e-3)
  assert cp2.opt_state == pytest.approx(2 * cp2.params, rel=1e-3)
  assert cp2.ema == cp2.params and cp2.grads == cp2.params
  # 1 clip per device either way; CP 8 leaves a quarter of the tokens per device.
  assert (cp2.local_batch, cp2.local_tokens) == (1, 15552)
  assert (cp8.local_batch, cp8.local_tokens) == (1, 3888)
  assert cp2.per_block_saved == 4 * cp8.per_block_saved
  bf16 = mp.plan_memory(cfg, mp.mesh_for(32, context=2), w, mu_dtype="bfloat16")
  assert cp2.opt_state - bf16.opt_state == pytest.approx(cp2.params / 2, rel=1e-3)
  with pytest.raises(ValueError, match="not divisible by context"):
    mp.plan_memory(cfg, mp.mesh_for(32, context=32), w)
  with pytest.raises(ValueError, match="remat policy 'none'"):
    mp.plan_memory(cfg.replace(remat_policy="none"), mp.mesh_for(8), w)


def test_single_gpu_plan_matches_measured_h100_peaks():
  """docs/benchmarks.md: cosmos_2b, batch 1, 24 x 54 x 96 latents on one H100.

  Measured peaks: save_attention 55.6 GiB (fp32 Adam mu) and 51.9 GiB (bf16 mu); full 55.6 GiB.
  OPTIMIZER_PHASE_TREES was fitted to the first number only; the other two are predictions.
  """
  cfg = dit_config.get_preset("cosmos_2b", remat_policy="save_attention")
  w = mp.Workload(batch=1)
  fp32 = mp.plan_memory(cfg, {"fsdp": 1}, w)
  bf16 = mp.plan_memory(cfg, {"fsdp": 1}, w, mu_dtype="bfloat16")
  full = mp.plan_memory(cfg.replace(remat_policy="full"), {"fsdp": 1}, w)
  # 1% = the rounding of the measured GiB figures plus the allocator's own bookkeeping.
  assert fp32.total / mp.GIB == pytest.approx(55.6, rel=0.01)
  assert bf16.total / mp.GIB == pytest.approx(51.9, rel=0.01)
  assert full.total / mp.GIB == pytest.approx(55.6, rel=0.01)


def test_scale_presets_are_consistent_and_fit_80gb():
  for name, p in presets_scale.PRESETS.items():
    c = presets_scale.get_config(name)
    cfg = dit_config.get_preset(c.model.preset, remat_policy=c.model.overrides.remat_policy)
    mesh = shd.MeshConfig(**c.mesh.to_dict()).shape(p.devices)
    assert mesh == (1, p.fsdp, p.context, 1), name
    assert c.data.frames % p.context == 0 and cfg.num_heads % p.context == 0, name  # Ulysses
    plan = mp.plan_memory(
      cfg, dict(zip(shd.MESH_AXES, mesh)),
      mp.Workload(
        c.data.batch_size, c.data.frames, c.data.height, c.data.width, c.data.text_tokens
      ),
    )
    assert plan.local_batch == 1, name
    # H100 80GB holds ~79 GiB; keep >= 10% for allocator slack and unmodelled transients
    # (the 2B single-GPU plan is ~8% under the measured peak, docs/scale_out.md).
    assert plan.total / mp.GIB < 0.9 * 79, (name, plan.total / mp.GIB)


def test_plan_cli_prints_one_table(capsys):
  argv = ["--preset", "cosmos_14b", "--devices", "32", "--remat", "full,save_attention"]
  assert plan_cli.main(argv) == 0
  out = capsys.readouterr().out
  assert "mesh data 1 x fsdp 16 x context 2 x tensor 1" in out
  rows = [l for l in out.splitlines() if l.startswith("| ")]
  assert rows[0] == "| GiB per device | full | save_attention |"
  saved = [float(x) for x in rows[5].split("|")[2:4]]  # the saved-activations row
  assert rows[5].startswith("| saved activations") and saved[0] < saved[1]
  assert plan_cli.main(["--devices", "7"]) == 2  # 7 GPUs cannot hold CP 2
  assert "not divisible" in capsys.readouterr().err
