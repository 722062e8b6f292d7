"""Weights out of training checkpoints, imported checkpoints, and restoring those onto a mesh."""

import jax
import ml_dtypes
import numpy as np
import pytest
from flax import nnx

from d4m_jax import sharding as shd
from d4m_jax.export import checkpoints, convert, families
from d4m_jax.models import dit, dit_config
from d4m_jax.training import checkpoint as ckpt_lib
from d4m_jax.training import optimizer as optim_lib
from d4m_jax.training import train_state as ts_lib

FAMILY = families.DIT
PRESET_CONFIG = {"model": {"preset": "tiny", "overrides": {"num_blocks": 3, "remat_policy": ""}}}


def _cfg():
  return dit_config.get_preset("tiny", num_blocks=3)


def _equal(a, b) -> bool:
  la, lb = jax.tree.leaves(nnx.to_pure_dict(a)), jax.tree.leaves(nnx.to_pure_dict(b))
  return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y))
                                    for x, y in zip(la, lb))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
  """A run workdir with a real TrainState checkpoint (params, AdamW state, EMA) at step 7."""
  cfg = _cfg()
  optimizer = optim_lib.make_optimizer(optim_lib.preset("v2w_2b"))
  rng = np.random.default_rng(0)
  # Random leaves built eagerly: compiling the jitted initialiser costs ~50 s on a cold cache.
  params = jax.tree.map(lambda s: rng.standard_normal(s.shape).astype(s.dtype),
                        FAMILY.abstract_params(cfg))
  ema = jax.tree.map(lambda x: x + 1.0, params)  # differs, so picking the wrong copy fails
  state = ts_lib.TrainState(step=np.int32(7), params=params, opt_state=optimizer.init(params),
                            ema=ema)
  workdir = tmp_path_factory.mktemp("run")
  with ckpt_lib.CheckpointManager(workdir / "ckpt", async_save=False) as mngr:
    mngr.save(7, state, config=PRESET_CONFIG)
  return workdir, jax.device_get(state)


def test_read_weights_takes_ema_by_default_and_params_on_request(run_dir):
  workdir, state = run_dir
  ema, cfg, info = checkpoints.read_weights(workdir, FAMILY)  # the workdir: ckpt/ is found
  assert info == {"checkpoint": str(workdir / "ckpt"), "step": 7, "weights": "ema",
                  "preset": "tiny"}
  assert cfg == _cfg() and _equal(ema, state.ema)
  assert all(isinstance(x, np.ndarray) for x in jax.tree.leaves(ema))  # host arrays only
  raw, _, info = checkpoints.read_weights(workdir / "ckpt", FAMILY, step=7, weights="params")
  assert info["weights"] == "params" and _equal(raw, state.params)


def test_read_weights_reads_the_student_of_a_distillation_run(run_dir, tmp_path):
  _, state = run_dir
  # A distillation state stores the generator as g_params / g_ema and its DiT config under
  # config.teacher.model; the discriminator heads (d_params) are not a DiT and are never read.
  distill = {"step": np.int32(3), "g_params": state.params, "g_ema": state.ema,
             "d_params": {"w": np.ones(3, np.float32)}}
  with ckpt_lib.CheckpointManager(tmp_path / "distill" / "ckpt", async_save=False) as mngr:
    mngr.save(3, distill, config={"teacher": PRESET_CONFIG})
  g_ema, cfg, info = checkpoints.read_weights(tmp_path / "distill", FAMILY)
  assert info["weights"] == "g_ema" and cfg == _cfg() and _equal(g_ema, state.ema)
  g, _, _ = checkpoints.read_weights(tmp_path / "distill", FAMILY, weights="g_params")
  assert _equal(g, state.params)


def test_read_weights_errors_name_the_problem(run_dir, tmp_path):
  workdir, state = run_dir
  with pytest.raises(FileNotFoundError, match="no checkpoint for step 3 .* available: \\[7\\]"):
    checkpoints.read_weights(workdir, FAMILY, step=3)
  with pytest.raises(FileNotFoundError, match="no checkpoint steps in"):
    checkpoints.read_weights(tmp_path, FAMILY)
  # Preset override that does not fit the stored shapes: every leaf path listed.
  with pytest.raises(ValueError, match=r"does not match preset 'cosmos_0p6b'.*\n  shape mis"):
    checkpoints.read_weights(workdir, FAMILY, preset="cosmos_0p6b")
  no_ema = tmp_path / "no_ema"
  with ckpt_lib.CheckpointManager(no_ema, async_save=False) as mngr:
    mngr.save(1, {"params": state.params, "ema": None}, config=PRESET_CONFIG)
  with pytest.raises(ValueError, match=r"no 'ema' weights in the checkpoint"):
    checkpoints.read_weights(no_ema, FAMILY, weights="ema")


def test_export_import_checkpoint_round_trip_is_bit_exact(run_dir, tmp_path):
  workdir, state = run_dir
  out = tmp_path / "dit.safetensors"
  summary = convert.export_checkpoint(workdir, out)
  assert summary["step"] == 7 and summary["weights"] == "ema" and summary["dtype"] == "fp32"
  imported = tmp_path / "imported"
  # The imported checkpoint records preset + overrides, so it exports again unchanged.
  result = convert.import_to_checkpoint(out, imported, preset="tiny", overrides={"num_blocks": 3})
  assert result["num_tensors"] == 4 + 3 * 20 + 3 and result["source"] == str(out)
  params = convert.import_params(out, FAMILY, _cfg())
  again, cfg, info = checkpoints.read_weights(imported, FAMILY)
  assert info["weights"] == "params" and cfg == _cfg() and _equal(again, state.ema)
  meta = ckpt_lib.CheckpointManager(imported, async_save=False).restore_metadata()
  assert meta["kind"] == "imported" and meta["config"]["model"]["name"] == "dit"
  with pytest.raises(FileExistsError, match="already holds checkpoint steps"):
    checkpoints.write_params(imported, params, family=FAMILY, preset="tiny")


def test_imported_params_restore_onto_a_training_mesh(run_dir, tmp_path):
  workdir, state = run_dir
  out = tmp_path / "dit.safetensors"
  convert.export_checkpoint(workdir, out, weights="params", dtype="bf16")  # like a release
  imported = tmp_path / "imported"
  convert.import_to_checkpoint(out, imported, preset="tiny", overrides={"num_blocks": 3})
  stored = ckpt_lib.CheckpointManager(imported, async_save=False)
  tree = stored._mngr.item_metadata(0)["state"].tree  # pylint: disable=protected-access
  assert {leaf.dtype for leaf in jax.tree.leaves(tree)} == {np.dtype(ml_dtypes.bfloat16)}
  stored.close()
  # The restore target trainer.train hands to init_params_from: abstract params with FSDP
  # shardings over the 8 fake devices.
  cfg = _cfg()
  optimizer = optim_lib.make_optimizer(optim_lib.preset("v2w_2b"))
  init = ts_lib.make_init_fn(lambda rngs: dit.DiT(cfg, rngs=rngs), optimizer, use_ema=True)
  mesh = shd.make_mesh(shd.MeshConfig(data=1, fsdp=-1, context=1, tensor=1))
  abstract = jax.eval_shape(init, jax.random.key(0))
  shardings = ts_lib.state_shardings(abstract, optimizer, mesh, shd.DEFAULT_RULES)
  target = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
                        abstract.params, shardings.params)
  restored = checkpoints.restore_params(imported, target)
  # Stored as the file's bf16 (lossless, half the memory); restored as the fp32 target.
  assert {x.dtype for x in jax.tree.leaves(restored)} == {np.dtype(np.float32)}
  rounded = jax.tree.map(lambda x: x.astype(ml_dtypes.bfloat16).astype(np.float32), state.params)
  assert _equal(restored, rounded)
  for leaf, want in zip(jax.tree.leaves(restored), jax.tree.leaves(shardings.params)):
    assert leaf.sharding == want


def test_import_of_a_file_that_does_not_fit_writes_nothing(run_dir, tmp_path):
  workdir, _ = run_dir
  out = tmp_path / "dit.safetensors"
  convert.export_checkpoint(workdir, out)
  with pytest.raises(families.StateDictError, match=r"shape mismatch: x_embedder.proj.1.weight"):
    convert.import_to_checkpoint(out, tmp_path / "wrong", preset="cosmos_0p6b")
  assert not (tmp_path / "wrong").exists()
