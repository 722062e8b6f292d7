"""``experiments.bench_report --smoke`` on the CPU: every row present, numbers sane."""

import re

import pytest

from experiments import bench_report


@pytest.mark.slow
def test_smoke_report_has_every_row(tmp_path):
  out = tmp_path / "report.md"
  # The eval part compiles a full MJX rollout (minutes on a 2-core CPU); it is exercised by
  # tests/experiments/test_evaluate.py, so the report test runs the other three parts.
  args = bench_report.parse_args(["--smoke", "--parts", "dit,sampling,env", "--out", str(out)])
  report = bench_report.run(args)
  assert out.read_text() == report
  assert report.startswith("### d4m-jax benchmark report: cpu x8 (cpu)")
  rows = [l for l in report.splitlines() if l.startswith("| ") and not l.startswith("| benchmark")]
  names = [r.split(" | ")[0][2:] for r in rows]
  assert names == [
    "DiT train step", "DiT train MFU", "DiT train memory",
    "sampling: teacher AB2 3 steps, guidance 7", "sampling: distilled 1 step",
    "sampling: distilled 2 steps", "sampling: distilled 4 steps", "env throughput (state only)",
  ], report
  assert "error" not in report
  step_s = float(re.search(r"\| ([0-9.]+) s/step", report).group(1))
  assert 0 < step_s < 60
  # Latency grows with DiT evaluations: teacher (2 x 4) > 4 > 1 student steps. Medians of one
  # timed call each on a shared CPU, so only the 8-vs-1 evaluation gap is asserted.
  lat = {n: float(re.search(rf"{re.escape(n)} \| [^|]+ \| ([0-9.]+) s/sample", report).group(1))
         for n in ("teacher AB2 3 steps, guidance 7", "distilled 1 step")}
  assert lat["teacher AB2 3 steps, guidance 7"] > lat["distilled 1 step"] > 0
  rate = float(re.search(r"\| ([0-9,]+) control steps/s", report).group(1).replace(",", ""))
  assert rate > 0


def test_parse_args_rejects_unknown_parts():
  with pytest.raises(SystemExit):
    bench_report.parse_args(["--parts", "dit,bogus"])
