"""`python -m experiments.evaluate` and `python -m experiments.bench_env --quick` on a real task.

Compile budget: the evaluation compiles one batched reset (B=2, state only), one rollout loop of
the scripted expert and the video renderer; the benchmark reuses that reset program (same HLO,
XLA's persistent cache from tests/conftest.py) and compiles one 5-step scan.
"""

import json
import os

import cv2
import numpy as np
import pytest

from experiments import bench_env, evaluate
from mjx_envs.tasks import SUITES

SUITE = "libero_spatial"
TASK = SUITES[SUITE].tasks[0]


@pytest.mark.slow
def test_evaluate_expert_table_json_and_videos(tmp_path, capsys):
  out_json, videos = tmp_path / "eval.json", tmp_path / "videos"
  result = evaluate.run(evaluate.parse_args([
    "--suite", SUITE, "--tasks", "0", "--policy", "expert", "--trials", "2",
    "--json", str(out_json), "--videos", str(videos), "--num_videos", "1", "--video_size", "32"]))
  data = json.loads(out_json.read_text())
  assert data == json.loads(json.dumps(result))
  task = data["suites"][SUITE]["tasks"][0]
  assert task["task"] == TASK and task["task_id"] == 0 and task["max_steps"] == 220
  assert task["init_indices"] == [0, 1]
  # The scripted expert solves these two initial states (mjx_envs.experts); a pick and place
  # takes it well over 20 steps, and success ends the episode before the 220-step limit.
  assert task["success"] == [True, True] and all(20 < s < 220 for s in task["steps"])
  assert data["overall"] == {"num_trials": 2, "num_successes": 2, "success_rate": 1.0}
  assert data["policy"] == "expert" and data["cameras"] == []  # built-in policies: state only
  printed = capsys.readouterr().out
  assert "2/2" in printed and "100.0%" in printed and "(suite)" in printed
  # One video of trial 0: its policy steps + the final state, agentview | wrist side by side.
  (path,) = [os.path.join(d, f) for d, _, fs in os.walk(videos) for f in fs]
  assert path.endswith(f"00_{TASK}__init00_success.mp4")
  cap = cv2.VideoCapture(path)
  frames = []
  while True:
    ok, frame = cap.read()
    if not ok:
      break
    frames.append(frame)
  assert len(frames) == task["steps"][0] + 1 and frames[0].shape == (32, 64, 3)
  # The two halves are different cameras (mp4 is lossy: compare means, not pixels).
  assert abs(float(frames[0][:, :32].mean()) - float(frames[0][:, 32:].mean())) > 2.0
  # The arm moves: the first and last agentview frames differ.
  assert np.abs(frames[0][:, :32].astype(float) - frames[-1][:, :32]).mean() > 2.0


def test_evaluate_rejects_unknown_policies_and_cpu_batches():
  with pytest.raises(ValueError, match="unknown policy 'oracle'"):
    evaluate.run(evaluate.parse_args(["--suite", SUITE, "--policy", "oracle"]))
  with pytest.raises(SystemExit):
    evaluate.parse_args(["--suite", SUITE, "--batch_size", "512"])


@pytest.mark.slow
def test_bench_env_quick_prints_a_table_on_cpu(capsys):
  rows = bench_env.run(bench_env.parse_args(["--quick", "--modes", "state", "--batches", "2,256"]))
  printed = capsys.readouterr().out
  assert "device: cpu" in printed and "dropping batch sizes > 128" in printed
  assert [r["batch"] for r in rows] == [2]  # 256 is refused on CPU
  row = rows[0]
  assert row["finite"] and row["steps_per_call"] == 5 and row["calls"] >= 2
  assert row["control_steps_per_s"] > 0
  np.testing.assert_allclose(row["physics_steps_per_s"], 25 * row["control_steps_per_s"])
  assert "control st/s" in printed
