"""The renderer benchmark script runs end to end on the CPU and prints its table."""

import os
import pathlib
import re
import subprocess
import sys


SCRIPT = pathlib.Path(__file__).parents[3] / "benchmarks" / "bench_render.py"


def test_bench_render_prints_a_row_per_configuration():
  env = dict(os.environ)
  env["XLA_FLAGS"] = "--xla_cpu_use_fusion_emitters=false"  # one device is enough here
  proc = subprocess.run(
    [sys.executable, str(SCRIPT), "--batches=1,2", "--res=16", "--shadows=on,off", "--seconds=0",
     "--nocompare"],
    capture_output=True, text=True, timeout=300, env=env, check=False,
  )
  assert proc.returncode == 0, proc.stderr[-2000:]
  out = proc.stdout
  assert "device: cpu" in out
  # The scene has ~50 drawn primitives of every type the renderer supports.
  drawn = int(re.search(r"(\d+) drawn", out).group(1))
  assert 45 <= drawn <= 65
  for kind in ("plane", "sphere", "capsule", "ellipsoid", "cylinder", "box"):
    assert kind in out
  rows = [line.split() for line in out.splitlines() if re.match(r"^\s+\d+\s+16\s", line)]
  assert len(rows) == 4  # 2 batches x 2 shadow settings
  for row in rows:
    worlds_s, images_s = float(row[6]), float(row[7])
    assert worlds_s > 0
    # Two cameras per world; both columns are printed rounded to whole numbers, so 2 x the rounded
    # worlds/s can be off from the rounded images/s by up to 1.5.
    assert abs(images_s - 2 * worlds_s) <= 1.5
