"""Imports upstream PyTorch weights (released Cosmos-Predict2 DiT, Wan2.1 VAE) as a checkpoint.

  python -m experiments.import_weights --from model-480p-16fps.pt --preset cosmos_2b --out DIR
  python -m experiments.import_weights --model tokenizer --preset wan2.1 \
      --from Wan2.1_VAE.safetensors --out DIR
  python -m experiments.import_weights --model act --preset act_base --from act.safetensors \
      --out DIR

Reads a ``.pt`` state dict (``net.*``, with or without ``net_ema.*``: EMA is taken when present,
``--noema`` for ``net.*``), a ``.safetensors`` or a ``.npz`` file; buffers (``pos_embedder.*``,
``accum_*``, ``*_extra_state``) are ignored; every missing, unexpected or mis-shaped key is
listed in one error before anything is written. Safetensors files are read one tensor at a time.
``DIR`` becomes a one-step orbax checkpoint (``{"params": ...}``; DiT tensors keep the file's
dtype, e.g. bf16 for a release, which restoring onto the fp32 training state casts exactly).
``d4m_jax.export.checkpoints.restore_params`` restores it onto a training mesh and
``experiments.export`` exports it again.
"""

from __future__ import annotations

from absl import app, flags

from d4m_jax.export import convert, families
from experiments import runtime


def define_flags() -> None:
  """Registers the flags; only when run as a program, since other entry points (and the
  test process, which imports several of them) define flags of the same names."""
  flags.DEFINE_string("from", None, "Upstream state dict (.pt, .pth, .safetensors, .npz).")
  flags.DEFINE_string("out", None, "New checkpoint directory.")
  flags.DEFINE_enum("model", "dit", sorted(families.FAMILIES), "Which model the file holds.")
  flags.DEFINE_string("preset", None, "Model preset (default: the family's released one).")
  flags.DEFINE_bool("ema", None, "DiT: read net_ema.* (default: when present).")
  flags.DEFINE_bool(
    "allow_pickle", False, "Let torch.load run the file's pickle code (trusted .pt files only)."
  )


def main(argv):
  del argv
  runtime.setup()
  s = convert.import_to_checkpoint(flags.FLAGS['from'].value, flags.FLAGS.out, model=flags.FLAGS.model,
                                   preset=flags.FLAGS.preset, use_ema=flags.FLAGS.ema,
                                   allow_pickle=flags.FLAGS.allow_pickle)
  print(f"imported {s['model']} {s['preset']}: {s['num_tensors']} tensors, "
        f"{s['num_parameters']:,} parameters from {s['source']} -> {s['checkpoint']}", flush=True)


if __name__ == "__main__":
  define_flags()
  flags.mark_flags_as_required(["from", "out"])
  app.run(main)
