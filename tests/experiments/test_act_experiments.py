"""Say-Dream-Act end to end: train_action (imagination cache, training, model card) and the
trained policy in closed loop through `python -m experiments.evaluate --policy d4m`.

The world model is a stand-in experiments.distill workdir: a randomly initialised tiny tokenizer
and tiny DiT saved exactly where and how the distillation job saves them (tokenizer/,
distill/ckpt with g_params / g_ema and the job's config), so every loader runs for real.
"""

import importlib.util
import json
import pathlib

import cv2
import jax
import numpy as np
import pytest

from d4m_jax.act import dataset as act_data
from d4m_jax.data import episode_writer
from d4m_jax.data import episodes as episodes_lib
from d4m_jax.models import dit, dit_config
from d4m_jax.tokenizer import config as tok_config
from d4m_jax.tokenizer import saved, vae
from d4m_jax.training import checkpoint as ckpt_lib
from experiments import act_policy, evaluate, train_action
from experiments.configs import train_action as train_action_config

LANGUAGE = "pick up the black bowl between the plate and the ramekin and place it on the plate"


def _episodes_module():
  # The step-encoding episode writer and parameter draw of tests/d4m_jax/act (importlib mode:
  # load by path).
  path = pathlib.Path(__file__).parents[1] / "d4m_jax" / "act" / "conftest.py"
  spec = importlib.util.spec_from_file_location("d4m_test_act_episodes_exp", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


@pytest.fixture(scope="module")
def world_model_dir(tmp_path_factory):
  root = tmp_path_factory.mktemp("distill_run")
  tcfg = tok_config.tiny_config(base_dim=4, num_res_blocks=1)
  draw = _episodes_module().draw_params
  saved.save_tokenizer(root / "tokenizer", draw(vae.init_abstract(tcfg)[1], 0), tcfg)
  params = draw(dit.init_abstract(dit_config.get_preset("tiny", dtype="float32"))[1], 1)
  config = {"pretokenize": {"num_keyframes": 9, "text_length": 4, "text_dim": 32},
            "tokenizer": {"data": {"height": 32, "width": 32}},
            "teacher": {"model": {"preset": "tiny", "overrides": {"dtype": "float32"}}},
            "collect": {"suite": "libero_spatial"}}
  with ckpt_lib.CheckpointManager(root / "distill" / "ckpt", async_save=False) as mngr:
    mngr.save(1, {"step": np.int32(1), "g_params": params, "g_ema": params,
                  "d_params": {"w": np.ones(2, np.float32)}}, config=config, force=True)
  return root


@pytest.fixture(scope="module")
def demos_dir(tmp_path_factory):
  out = tmp_path_factory.mktemp("demos")
  m = _episodes_module()
  eps = [m.make_episode(k, n, 32) for k, n in enumerate([14, 12, 16])]
  episode_writer.write_episode_file(out / "bowl_demo.hdf5", eps,
                                    {"language": LANGUAGE, "task_name": "bowl"},
                                    compression="none")
  return out


def _config(world_model_dir, demos_dir, source):
  c = train_action_config.get_config("test")
  c.world_model.dir = str(world_model_dir)
  c.imagination.source = source
  c.data.path = str(demos_dir)
  c.model.preset = "tiny"
  c.model.overrides.text_dim = c.text.dim = 32
  c.text.length = 4
  return c


@pytest.mark.slow
def test_train_then_evaluate_the_d4m_policy_in_closed_loop(world_model_dir, demos_dir, tmp_path):
  workdir = tmp_path / "act"
  report = train_action.run(_config(world_model_dir, demos_dir, "world_model"), str(workdir))
  assert report["last_metrics"]["step"] == 4 and np.isfinite(report["last_metrics"]["train/loss"])
  card = act_policy.read_card(str(workdir))
  assert card["imagination"]["source"] == "world_model"
  assert card["imagination"]["world_model"]["dit_dir"] == str(world_model_dir / "distill")
  assert card["data"]["train_demos"] + card["data"]["val_demos"] == 3
  # The imagination cache holds one imagined video per demo, made by the world model: frame 0
  # is its reconstruction of the demo's first frame (a random tokenizer: not the frame itself).
  with episodes_lib.open_episodes(demos_dir) as eps:
    cache = act_policy.imagination.ImaginationCache(str(workdir / "imagination"), eps,
                                                    act_policy.load_action_model(
                                                      str(workdir))[0])
    video = cache.imagined(2)
    assert video.shape == (8, 32, 32, 3) and video.dtype == np.uint8
    assert not np.array_equal(video[0], video[-1])
    normalizer = act_data.fit_normalizer(eps, [0, 1])
  np.testing.assert_allclose(card["normalizer"]["action_mean"], normalizer.action_mean, rtol=1e-6)
  # Re-running reuses the checkpoint (resume at the last step) and the cache.
  again = train_action.run(_config(world_model_dir, demos_dir, "world_model"), str(workdir))
  assert again["last_metrics"].get("step", 4) == 4  # nothing left to train: no new metrics
  assert sorted(int(n.name) for n in (workdir / "ckpt").iterdir() if n.name.isdigit()) == [4]
  # Closed loop on the real task: the world model imagines inside the compiled rollout, the
  # action model acts on 32 px renders of both cameras.
  out_json, videos = tmp_path / "eval.json", tmp_path / "videos"
  result = evaluate.run(evaluate.parse_args([
    "--suite", "libero_spatial", "--tasks", "0", "--policy", "d4m", "--checkpoint",
    str(workdir), "--trials", "2", "--max_steps", "3", "--image_size", "32", "--json",
    str(out_json), "--videos", str(videos), "--num_videos", "1", "--video_size", "32"]))
  task = result["suites"]["libero_spatial"]["tasks"][0]
  assert task["num_trials"] == 2 and task["steps"] == [3, 3]  # an untrained policy: no success
  assert json.loads(out_json.read_text())["checkpoint"] == str(workdir)
  # The video shows agentview | wrist | the imagined keyframes: 3 steps + the final state.
  (path,) = list(videos.rglob("*.mp4"))
  cap = cv2.VideoCapture(str(path))
  frames = []
  while True:
    ok, frame = cap.read()
    if not ok:
      break
    frames.append(frame)
  assert len(frames) == 4 and frames[0].shape == (32, 96, 3)


def test_sources_and_card_errors(world_model_dir, demos_dir, tmp_path):
  c = _config(world_model_dir, demos_dir, "auto")
  assert train_action.resolve_source(c, train_action.world_model_spec(**c.world_model)) == "world_model"
  c.world_model.dir = str(tmp_path)  # no distilled model there
  assert train_action.resolve_source(c, train_action.world_model_spec(**c.world_model)) == "oracle"
  c.imagination.source = "world_model"
  with pytest.raises(FileNotFoundError, match="holds no distilled world model"):
    train_action.resolve_source(c, train_action.world_model_spec(**c.world_model))
  c.imagination.source = "dreams"
  with pytest.raises(ValueError, match="auto, world_model, oracle or none"):
    train_action.resolve_source(c, None)
  with pytest.raises(FileNotFoundError, match="no action-model card"):
    act_policy.read_card(str(tmp_path))
  with pytest.raises(SystemExit):
    evaluate.parse_args(["--suite", "libero_spatial", "--policy", "d4m"])  # no --checkpoint


def test_oracle_imagination_finds_the_demo_of_each_initial_state(demos_dir):
  cfg = act_policy.act_config.get_config("tiny")
  table = act_policy.oracle_table(str(demos_dir), "bowl", cfg)
  assert table["first"].shape == (3, 32, 32, 3) and table["videos"].shape == (3, 8, 32, 32, 3)
  with episodes_lib.open_episodes(demos_dir) as eps:
    # The policy sees the env's render at reset (here 48 px: resized to the table's 32).
    firsts = np.stack([np.repeat(np.repeat(eps.frames(i, "agentview_rgb", [0])[0], 3, 0), 3, 1)
                       for i in (2, 0)])[:, :48, :48]
  got = np.asarray(jax.jit(act_policy.oracle_imagine)(table, firsts, None, None))
  np.testing.assert_array_equal(got, table["videos"][[2, 0]])
  with pytest.raises(FileNotFoundError, match="no demos of 'cup'"):
    act_policy.oracle_table(str(demos_dir), "cup", cfg)


def test_ablation_table_and_source_check():
  from experiments import ablate_act  # pylint: disable=import-outside-toplevel

  rows = {"none": {"suites": {"libero_spatial": 0.2}, "overall": 0.2},
          "world_model": {"suites": {"libero_spatial": 0.5}, "overall": 0.5}}
  table = ablate_act.format_table(rows).splitlines()
  assert "libero_spatial" in table[0] and table[2].split() == ["none", "20.0%", "20.0%"]
  assert table[3].split() == ["world_model", "50.0%", "50.0%"]
  with pytest.raises(ValueError, match="unknown ablation sources"):
    ablate_act.run(train_action_config.get_config("test"), "/tmp/x", ("dream",))
