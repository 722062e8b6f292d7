"""The imagination ablation of the action model in one command.

  python -m experiments.ablate_act [--config experiments/configs/train_action.py:VARIANT]
      [--workdir DIR] [--sources none,oracle,world_model] [--json FILE]

Trains the same action model three ways (``experiments.train_action``, one workdir each under
``DIR/<source>``) and scores each in closed loop on the config's evaluation suite and tasks:

  none         no imagination: the model without video tokens.
  oracle       trained on the demos' own keyframes; evaluated with the scripted expert's keyframes
               of the same initial state (``experiments.act_policy.oracle_table``) as its
               "imagination": what a perfect world model would give.
  world_model  trained on, and acting with, the distilled world model's imagined keyframes.

Prints one table (success per suite and overall for each source) and writes it to
``DIR/ablation.json``. Stages already done in a source's workdir are reused.
"""

from __future__ import annotations

import copy
import json
import os
import time

from absl import app, flags
from ml_collections import config_flags

from mjx_envs import evaluation as _mjx_evaluation

_mjx_evaluation.configure_cpu_xla_flags()  # before JAX initialises its backend (MJX on CPU)

from experiments import act_policy, evaluate, runtime, train_action  # noqa: E402

SOURCES = ("none", "oracle", "world_model")


def define_flags() -> None:
  config_flags.DEFINE_config_file(
    "config", os.path.join(os.path.dirname(__file__), "configs", "train_action.py"),
    "train_action config shared by every source.")
  flags.DEFINE_string("workdir", "runs/ablate_act", "Root directory (one workdir per source).")
  flags.DEFINE_string("sources", ",".join(SOURCES), "Comma-separated subset of " + str(SOURCES))
  flags.DEFINE_string("json", "", "Also write the table here.")


def evaluate_source(config, source: str, workdir: str, log) -> dict:
  """The closed-loop results of one trained source (``experiments.evaluate`` JSON)."""
  argv = train_action.eval_argv(config, workdir)
  if source == "oracle":
    argv += ["--oracle_demos", act_policy.read_card(workdir)["data"]["path"]]
  log(f"[{source}] evaluating: python -m experiments.evaluate {' '.join(argv)}")
  return evaluate.run(evaluate.parse_args(argv))


def format_table(rows: dict[str, dict]) -> str:
  suites = sorted({s for r in rows.values() for s in r["suites"]})
  head = f"{'imagination':<14}" + "".join(f"{s:>18}" for s in suites) + f"{'overall':>12}"
  lines = [head, "-" * len(head)]
  for source, r in rows.items():
    cells = "".join(f"{100 * r['suites'][s]:>17.1f}%" for s in suites)
    lines.append(f"{source:<14}{cells}{100 * r['overall']:>11.1f}%")
  return "\n".join(lines)


def run(config, root: str, sources=SOURCES, log_fn=print, json_path: str = "") -> dict:
  """Trains and evaluates each source; returns ``{source: {"suites", "overall", ...}}``."""
  unknown = [s for s in sources if s not in SOURCES]
  if unknown:
    raise ValueError(f"unknown ablation sources {unknown}; known: {SOURCES}")
  if config.eval.trials <= 0:
    raise ValueError("the ablation needs closed-loop trials: set --config.eval.trials > 0")
  rows = {}
  for source in sources:
    c = copy.deepcopy(config)
    c.imagination.source = source
    c.eval.trials = 0  # evaluated below, with the oracle's demos where needed
    workdir = os.path.join(os.path.abspath(root), source)
    t0 = time.perf_counter()
    train_action.run(c, workdir, log_fn=log_fn)
    t1 = time.perf_counter()
    out = evaluate_source(config, source, workdir, log_fn)
    rows[source] = {"suites": {k: v["success_rate"] for k, v in out["suites"].items()},
                    "overall": out["overall"]["success_rate"],
                    "num_trials": out["overall"]["num_trials"],
                    "train_seconds": round(t1 - t0, 1),
                    "eval_seconds": round(time.perf_counter() - t1, 1)}
  table = format_table(rows)
  log_fn("\n" + table)
  report = {"rows": rows, "table": table}
  runtime.write_report(report, os.path.join(root, "ablation.json"), json_path)
  return report


def main(argv):
  del argv
  runtime.setup()
  f = flags.FLAGS
  sources = tuple(s for s in f.sources.split(",") if s)
  report = run(f.config, f.workdir, sources, json_path=f.json)
  print(json.dumps(report["rows"]), flush=True)


if __name__ == "__main__":
  define_flags()
  app.run(main)
