"""Data entry points end to end: import_data (CLI), pretokenize -> LatentShardDataset -> adapt."""

import importlib.util
import json
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest

from d4m_jax import text
from d4m_jax.data import episodes, keyframes, latent_shards
from d4m_jax.data import frames as frames_lib
from d4m_jax.tokenizer import config as tok_config
from d4m_jax.tokenizer import saved, upstream_names, vae
from experiments import adapt, import_data, pretokenize
from experiments.configs import adapt as adapt_config


def _layouts():
  # The source-layout writers shared with tests/d4m_jax/data (importlib mode: load by path).
  path = pathlib.Path(__file__).parents[1] / "d4m_jax" / "data" / "data_layouts.py"
  spec = importlib.util.spec_from_file_location("d4m_test_data_layouts_exp", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def test_import_data_cli_libero_and_lerobot(tmp_path):
  layouts = _layouts()
  src = tmp_path / "libero" / "libero_object"
  demos = layouts.write_libero_file(str(src / "pick_up_the_soup_demo.hdf5"), [4, 6],
                                    language="pick up the alphabet soup")
  out = tmp_path / "out"
  proc = subprocess.run(
    [sys.executable, "-m", "experiments.import_data", "--format", "libero_hdf5", str(src),
     str(out)], capture_output=True, text=True, timeout=300)
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert json.loads(proc.stdout)["episodes"] == 2
  summary = json.loads((out / "import_summary.json").read_text())
  assert summary["files"][0]["path"].endswith("libero_object/pick_up_the_soup_demo.hdf5")
  with episodes.open_episodes(out) as ds:
    np.testing.assert_array_equal(ds[1].frames["agentview_rgb"], demos[1]["obs/agentview_rgb"])
  # A bad source exits non-zero with the file and key in the message.
  bad = tmp_path / "bad" / "x_demo.hdf5"
  layouts.write_libero_file(str(bad), [3], with_attrs=False)
  proc = subprocess.run(
    [sys.executable, "-m", "experiments.import_data", "--format", "libero_hdf5", str(bad),
     str(tmp_path / "out2")], capture_output=True, text=True, timeout=300)
  assert proc.returncode != 0 and f"{bad}: /data attr 'macros_image_convention'" in proc.stderr
  # LeRobot through the same entry point (in process).
  lr = tmp_path / "lr"
  layouts.write_lerobot(str(lr), [(5, "stack the cups")])
  s = import_data.run("lerobot", str(lr), str(tmp_path / "out3"), suite="real",
                      camera_map=import_data.parse_camera_map("wrist_image=wrist_rgb"),
                      progress=False)
  assert s["episodes"] == 1
  with episodes.open_episodes(tmp_path / "out3" / "real") as ds:
    assert sorted(ds.infos[0].cameras) == ["agentview_rgb", "wrist_rgb"]
    assert ds[0].language == "stack the cups"


def test_pretokenize_to_shards_then_adapt(tmp_path):
  layouts = _layouts()
  # Episodes of several lengths, shorter and longer than the 13 keyframes, two tasks. 13 frames
  # at 64 x 64 tokenize to latents [4, 8, 8, 16], the clip shape of the shard test in
  # test_world_model_experiments.py: the same train step, so the persistent compilation cache
  # serves whichever of the two runs second.
  src = tmp_path / "episodes" / "libero_spatial"
  layouts.write_libero_file(str(src / "pick_up_the_bowl_demo.hdf5"), [5, 23], language="pick up")
  layouts.write_libero_file(str(src / "open_the_drawer_demo.hdf5"), [14], language="open it")
  cfg = tok_config.get_preset("tiny")
  # Random weights drawn on the host: vae.init_params compiles the whole initialiser (~45 s on a
  # loaded 2-core CI box), and this test only needs some fixed, finite tokenizer.
  graphdef, abstract = vae.init_abstract(cfg)
  rng = np.random.default_rng(0)
  params = jax.tree.map(
    lambda a: (rng.normal(size=a.shape) / np.sqrt(max(np.prod(a.shape[:-1]), 1))).astype(a.dtype),
    abstract)
  encoder = text.HashTextEncoder(length=16, dim=32)  # the tiny DiT's text width
  shard_dir = tmp_path / "latents"
  with episodes.open_episodes(tmp_path / "episodes") as ds:
    summary = pretokenize.run(ds, (graphdef, params, cfg), encoder, str(shard_dir),
                              num_keyframes=13, size=(64, 64), shard_size=2, batch_size=2,
                              progress=False)
    with pytest.raises(ValueError, match="already has 2 shards"):
      pretokenize.run(ds, (graphdef, params, cfg), encoder, str(shard_dir), num_keyframes=13,
                      size=(64, 64), progress=False)
    with pytest.raises(ValueError, match="num_keyframes 8 must be 1 \\+ 4 k"):
      pretokenize.run(ds, (graphdef, params, cfg), encoder, str(tmp_path / "x"), num_keyframes=8,
                      size=(64, 64), progress=False)
    infos = ds.infos
    # The first clip, encoded directly, for comparison with what the shard holds.
    steps0 = keyframes.keyframe_indices(infos[0].num_steps, 13)
    video0 = frames_lib.resize_area(ds.frames(0, "agentview_rgb", steps0), (64, 64))
  assert summary["clips"] == 3 and summary["shards"] == ["shard-00000.npz", "shard-00001.npz"]
  assert summary["latent_shape"] == [4, 8, 8, 16]  # 13 = 1 + 4*3 frames -> 4 latents, 64/8 = 8
  data = latent_shards.LatentShardDataset(shard_dir, batch_size=2, text_tokens=16)
  assert len(data) == 3 and data.clip_shape == (4, 8, 8, 16) and data.text_dim == 32
  for i, info in enumerate(infos):
    meta = data.metadata(i)
    assert str(meta["source_file"]) == info.file and str(meta["source_demo"]) == info.demo
    assert str(meta["language"]) == info.language and int(meta["num_steps"]) == info.num_steps
    np.testing.assert_array_equal(meta["source_steps"],
                                  keyframes.keyframe_indices(info.num_steps, 13))
    # Text: the encoder's embedding, zero-padded to 16 (float16 storage: rtol 2^-10).
    np.testing.assert_allclose(data.clip(i)[1], encoder.encode([info.language])[0], rtol=2**-10,
                               atol=1e-3)
  # Same batch shape as pretokenize's calls, so the compiled program is reused.
  direct = np.asarray(jax.jit(vae.encode, static_argnums=0)(graphdef, params,
                                                             np.stack([video0, video0])))[0]
  assert np.all(np.isfinite(direct)) and np.std(direct) > 1e-3
  # float16 storage of latents of magnitude ~1: absolute error <= ~1e-3.
  np.testing.assert_allclose(data.clip(0)[0], direct, atol=2e-3, rtol=2**-10)

  config = adapt_config.get_config("tiny")
  with config.unlocked():
    config.data.kind, config.data.path, config.data.batch_size = "shards", str(shard_dir), 2
    config.trainer.num_steps, config.trainer.log_every = 2, 1
    config.trainer.save_every, config.trainer.eval_every = 0, 0
  logs = []
  metrics = adapt.run(config, str(tmp_path / "run"), logs.append)
  assert metrics["step"] == 2 and np.isfinite(metrics["train/loss"])
  assert any(line.startswith("step 2/2") for line in logs)


def test_pretokenize_loads_an_upstream_state_dict(tmp_path):
  cfg = tok_config.get_preset("tiny")
  _, abstract = vae.init_abstract(cfg)
  rng = np.random.default_rng(1)
  params = jax.tree.map(lambda a: rng.normal(size=a.shape).astype(a.dtype), abstract)
  path = tmp_path / "tiny_vae.npz"
  np.savez(path, **upstream_names.to_torch_state_dict(params, cfg))
  _, loaded, loaded_cfg = pretokenize.load_tokenizer("tiny", str(path))
  assert loaded_cfg == cfg
  for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(loaded)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  # latent_stats.json (train_tokenizer's output) overrides the normalisation.
  stats = tmp_path / "latent_stats.json"
  stats.write_text(json.dumps({"latent_mean": [0.5] * 16, "latent_std": [2.0] * 16}))
  _, _, cfg2 = pretokenize.load_tokenizer("tiny", str(path), latent_stats=str(stats))
  assert cfg2.latent_mean == (0.5,) * 16 and cfg2.latent_std == (2.0,) * 16
  with pytest.raises(FileNotFoundError, match="no such file or directory"):
    pretokenize.load_tokenizer("tiny", str(tmp_path / "missing.npz"))
  # A saved tokenizer directory (what train_tokenizer leaves in its workdir) brings its config.
  small = tok_config.get_preset("tiny", base_dim=8, latent_mean=[0.25] * 16)
  _, small_abstract = vae.init_abstract(small)
  small_params = jax.tree.map(lambda a: rng.normal(size=a.shape).astype(a.dtype), small_abstract)
  saved.save_tokenizer(tmp_path / "run", small_params, small)
  _, loaded, loaded_cfg = pretokenize.load_tokenizer("tiny", str(tmp_path / "run"))
  assert loaded_cfg == small
  for a, b in zip(jax.tree.leaves(small_params), jax.tree.leaves(loaded)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  with pytest.raises(FileNotFoundError, match="a saved tokenizer"):
    pretokenize.load_tokenizer("tiny", str(tmp_path))


@pytest.mark.parametrize("convention", ["opencv", "opengl"])
def test_reader_reads_what_collect_writes(tmp_path, convention):
  from mjx_envs.data import libero_hdf5  # the collect writer itself (d4m_jax must not import it)

  rng = np.random.default_rng(0)
  upright = [_layouts().frames(t, seed=t) for t in (4, 6)]
  demos = [
    libero_hdf5.Episode(
      actions=rng.uniform(-1, 1, (t, 7)), states=rng.normal(size=(t, 10)),
      robot_states=rng.normal(size=(t, 9)),
      obs={"agentview_rgb": v if convention == "opencv" else v[:, ::-1],
           "joint_states": rng.normal(size=(t, 7))},
      final_obs={"agentview_rgb": v[-1:]}, gripper_accum=np.zeros((t, 2)), success=True,
      attrs={"init_index": k},
    ) for k, (t, v) in enumerate(zip((4, 6), upright))
  ]
  path = libero_hdf5.demo_file_path(str(tmp_path), "libero_spatial", "pick_up_the_bowl")
  attrs = {"format": libero_hdf5.FORMAT, "task_name": "pick_up_the_bowl",
           "language": "pick up the bowl", "macros_image_convention": convention}
  libero_hdf5.append_demos(path, demos, attrs, {"next_attempt": 2, "attempts": 2,
                                                "attempt_successes": 2}, compression="gzip")
  with episodes.open_episodes(tmp_path) as ds:
    assert len(ds) == 2 and ds.infos[1].cameras == ("agentview_rgb",)
    ep = ds[1]
    assert ep.task == "pick_up_the_bowl" and ep.language == "pick up the bowl"
    np.testing.assert_array_equal(ep.frames["agentview_rgb"], upright[1])
    np.testing.assert_array_equal(ep.actions, demos[1].actions)
    np.testing.assert_array_equal(ep.extras["gripper_accum"], demos[1].gripper_accum)
    np.testing.assert_array_equal(ds.frames(0, "agentview_rgb", [3, 0]), upright[0][[3, 0]])
