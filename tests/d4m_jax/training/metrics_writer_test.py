"""MetricsWriter: event files read back, console line format, non-zero-process silence."""

import os

import jax.numpy as jnp
import numpy as np
import pytest

from d4m_jax.training import metrics_writer as mw


class _Clock:
  def __init__(self):
    self.t = 100.0

  def __call__(self):
    return self.t


def test_event_file_round_trip(tmp_path):
  logdir = tmp_path / "tb"
  rows = {1: (0.5, 4.3e-5, 2.5), 2: (0.25, 4.2e-5, 1.5), 10: (0.125, 4.1e-5, 0.75)}
  with mw.MetricsWriter(logdir, log_fn=lambda _: None) as writer:
    for step, (loss, lr, gn) in rows.items():
      # Mixed jax / NumPy / Python scalars, as a train loop produces them.
      row = {"train/loss": jnp.float32(loss), "train/lr": np.float64(lr), "train/grad_norm": gn}
      writer.write_scalars(step, row)
  files = [f for f in os.listdir(logdir) if f.startswith("events.out.tfevents.")]
  assert len(files) == 1 and os.path.getsize(logdir / files[0]) > 0
  back = mw.read_scalars(logdir)
  assert set(back) == {"train/loss", "train/lr", "train/grad_norm"}
  for i, tag in enumerate(("train/loss", "train/lr", "train/grad_norm")):
    assert [s for s, _ in back[tag]] == list(rows)
    # Event files store float32 (simple_value).
    np.testing.assert_allclose([v for _, v in back[tag]], [r[i] for r in rows.values()], rtol=1e-7)


def test_console_lines_rate_and_eta():
  lines, clock = [], _Clock()
  writer = mw.MetricsWriter(None, total_steps=1000, log_fn=lines.append, clock=clock)
  metrics = {
    "train/loss": jnp.float32(0.123456),
    "train/lr": 2.5895e-05,
    "train/grad_norm": 0.876,
    "other": 3.0,  # Not a console key: only in event files.
  }
  first = writer.log_progress(100, metrics)
  assert first == "step 100/1000 | loss 0.1235 | lr 2.589e-05 | grad_norm 0.876"
  clock.t += 50.0  # 200 steps in 50 s -> 4 steps/s; 700 steps left -> 175 s.
  second = writer.log_progress(300, metrics)
  assert second == (
    "step 300/1000 | loss 0.1235 | lr 2.589e-05 | grad_norm 0.876 | 4 steps/s | eta 2m55s"
  )
  assert lines == [first, second]
  no_total = mw.MetricsWriter(None, log_fn=lines.append, clock=clock)
  assert no_total.format_progress(7, {"train/loss": 1.0}, 2.0) == "step 7 | loss 1 | 2 steps/s"
  assert mw.format_duration(3725) == "1h02m05s" and mw.format_duration(7) == "7s"


def test_disabled_writer_writes_nothing(tmp_path):
  lines = []
  writer = mw.MetricsWriter(tmp_path / "tb", log_fn=lines.append, enabled=False)
  writer.write_scalars(1, {"train/loss": 1.0})
  assert writer.log_progress(1, {"train/loss": 1.0}) is None
  writer.close()
  assert not (tmp_path / "tb").exists() and lines == []


def test_bad_input_errors(tmp_path):
  with mw.MetricsWriter(tmp_path / "tb", log_fn=lambda _: None) as writer:
    expected = r"metric 'train/hist' must be a scalar, got shape \(3,\)"
    with pytest.raises(ValueError, match=expected):
      writer.write_scalars(1, {"train/hist": jnp.ones(3)})
  with pytest.raises(FileNotFoundError, match="no events"):
    mw.read_scalars(tmp_path / "empty")
