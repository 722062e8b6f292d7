"""The paper's denoising-step ablation for a teacher: 1, 5, 10, 20, 35 AB2 steps.

  python -m experiments.ablate_steps [--config experiments/configs/distill.py:VARIANT]
      [--workdir DIR] [--steps 1,5,10,20,35] [--json FILE]

Uses (or makes, as ``experiments.distill`` does) the teacher of ``--workdir`` and samples the same
evaluation clips with each step count; prints the table (seconds per video, FVD, SSIM, PSNR,
LPIPS) and writes ``<workdir>/ablate_steps/table.json`` and ``steps.png`` (one panel per metric
against the number of steps, drawn with OpenCV).
"""

from __future__ import annotations

import os

import numpy as np
from absl import app, flags, logging

from experiments import distill

METRICS = (("sec_per_video", "s / video"), ("fvd", "FVD"), ("ssim", "SSIM"), ("psnr", "PSNR"),
           ("lpips", "LPIPS"))


def run(config, workdir: str, steps=(1, 5, 10, 20, 35), log_fn=None, json_path: str = "") -> dict:
  """The step table of the teacher in ``workdir``; returns the report."""
  log = log_fn or logging.info
  workdir = os.path.abspath(workdir)
  p = distill.prepare_teacher(config, workdir, log)
  if hasattr(p["dataset"], "close"):  # only the evaluation clips are read: no prefetching
    p["dataset"].close()
  cfg = distill.eval_config(config, {"teacher_steps": tuple(int(s) for s in steps),
                                     "student_steps": ()})
  evaluation = distill.distill_eval
  rows, _ = evaluation.evaluate(cfg, p["graphdef"], p["teacher"], None,
                                distill.eval_batch(config, p["dataset"]),
                                evaluation.make_decoder(p["tokenizer"]), p["mesh"], p["rules"], log)
  out = os.path.join(workdir, "ablate_steps")
  report = {"rows": rows, "png": distill.video_files.write_png(os.path.join(out, "steps.png"),
                                                                plot_rows(rows))}
  distill.runtime.write_report(report, os.path.join(out, "table.json"), json_path)
  log("\n" + distill.format_table(rows))
  return report


def _panel(xs, ys, title: str, size=(240, 320)) -> np.ndarray:
  """One white [H, W, 3] uint8 line plot of ys against log-spaced xs, with min / max labels."""
  import cv2  # pylint: disable=import-outside-toplevel

  h, w = size
  img = np.full((h, w, 3), 255, np.uint8)
  left, right, top, bottom = 50, 15, 30, 35
  cv2.putText(img, title, (left, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
  cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
  pts = [(x, y) for x, y in zip(xs, ys) if y is not None and np.isfinite(y)]
  if not pts:
    return img
  lx = np.log(np.asarray([x for x, _ in pts], np.float64))
  vy = np.asarray([y for _, y in pts], np.float64)
  x0, x1 = lx.min(), max(lx.max(), lx.min() + 1e-9)
  y0, y1 = vy.min(), vy.max()
  pad = (y1 - y0) * 0.1 or max(abs(y0) * 0.1, 1e-6)
  y0, y1 = y0 - pad, y1 + pad
  px = left + (lx - x0) / (x1 - x0) * (w - left - right)
  py = (h - bottom) - (vy - y0) / (y1 - y0) * (h - top - bottom)
  poly = np.stack([px, py], -1).round().astype(np.int32)
  cv2.polylines(img, [poly], False, (200, 60, 20), 2, cv2.LINE_AA)
  for (x, _), (u, v) in zip(pts, poly):
    cv2.circle(img, (int(u), int(v)), 3, (200, 60, 20), -1, cv2.LINE_AA)
    cv2.putText(img, str(x), (int(u) - 6, h - bottom + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                (0, 0, 0), 1, cv2.LINE_AA)
  for val, yy in ((y1 - pad, top + 10), (y0 + pad, h - bottom - 4)):
    cv2.putText(img, f"{val:.3g}", (2, yy), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1,
                cv2.LINE_AA)
  cv2.putText(img, "steps (log)", (w // 2 - 30, h - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
              (90, 90, 90), 1, cv2.LINE_AA)
  return img


def plot_rows(rows) -> np.ndarray:
  """The step ablation as one RGB image: a panel per metric side by side, [240, 5 * 320, 3]."""
  xs = [r["steps"] for r in rows]
  return np.concatenate([_panel(xs, [r[k] for r in rows], label) for k, label in METRICS], axis=1)


def main(argv):
  del argv
  distill.runtime.setup()
  f = flags.FLAGS
  steps = [int(s) for s in f.steps.split(",") if s.strip()]
  run(f.config, f.workdir, steps, log_fn=lambda s: print(s, flush=True), json_path=f.json)


if __name__ == "__main__":
  distill.define_flags()  # --config (a distill config), --workdir, --json
  flags.DEFINE_string("steps", "1,5,10,20,35", "Comma-separated teacher step counts.")
  app.run(main)
