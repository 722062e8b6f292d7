"""Exports a trained model as an upstream PyTorch state dict (safetensors, optionally ``.pt``).

  python -m experiments.export --checkpoint DIR --out model.safetensors \
      [--model dit|tokenizer|act] [--step N] [--ema | --raw] [--dtype fp32|bf16] [--pt model.pt]

``DIR`` is a checkpoint directory (or a run workdir holding ``ckpt/``) written by
``experiments.adapt``, ``experiments.train_tokenizer`` or ``experiments.import_weights``. The DiT
is written with the Cosmos-Predict2 names (``net.`` prefix, Linear weights ``[out, in]``, blocks
unstacked to ``blocks.i.*``), loadable by the official pipeline (``--dit_path``); the tokenizer
with the Wan2.1 VAE names, the action model with our LeRobot-style ACT names
(``d4m_jax.act.upstream_names``; ``d4m_jax.act.torch_module.load_exported`` runs the file in
PyTorch). EMA weights are exported when the checkpoint has them (``--raw`` for
the trained parameters). ``model.json`` beside the output records the config, source and step.
"""

from __future__ import annotations

from absl import app, flags

from d4m_jax.export import convert, families
from experiments import runtime


def define_flags() -> None:
  """Registers the flags; only when run as a program, since other entry points (and the
  test process, which imports several of them) define flags of the same names."""
  flags.DEFINE_string("checkpoint", None, "Checkpoint directory or run workdir.")
  flags.DEFINE_string("out", None, "Output .safetensors file.")
  flags.DEFINE_string("pt", None, "Also write a torch.save state dict here (needs torch).")
  flags.DEFINE_enum("model", "dit", sorted(families.FAMILIES), "Which model is stored.")
  flags.DEFINE_integer("step", None, "Checkpoint step (default: the latest).")
  flags.DEFINE_bool("ema", None, "Require the EMA weights (default: EMA when present).")
  flags.DEFINE_bool("raw", False, "Export the raw trained parameters instead of the EMA.")
  flags.DEFINE_enum("dtype", "fp32", sorted(convert.DTYPES), "Exported tensor dtype.")
  flags.DEFINE_string("preset", None, "Override the preset recorded in the checkpoint.")


def main(argv):
  del argv
  runtime.setup()
  if flags.FLAGS.ema and flags.FLAGS.raw:
    raise app.UsageError("--ema and --raw exclude each other")
  # --raw (or --noema): the trained params; --ema: require the EMA; neither: EMA when present.
  weights = "params" if flags.FLAGS.raw or flags.FLAGS.ema is False else ("ema" if flags.FLAGS.ema else None)
  summary = convert.export_checkpoint(
    flags.FLAGS.checkpoint, flags.FLAGS.out, model=flags.FLAGS.model, step=flags.FLAGS.step, weights=weights,
    dtype=flags.FLAGS.dtype, pt=flags.FLAGS.pt, preset=flags.FLAGS.preset,
  )
  print(f"exported {summary['model']} {summary['preset']} step {summary['step']} "
        f"({summary['weights']}, {summary['dtype']}): {summary['num_tensors']} tensors, "
        f"{summary['num_parameters']:,} parameters -> {summary['safetensors']}"
        + (f" and {summary['pt']}" if "pt" in summary else ""), flush=True)


if __name__ == "__main__":
  define_flags()
  flags.mark_flags_as_required(["checkpoint", "out"])
  app.run(main)
