"""Prints a model's parameter count and, with --keys, its upstream PyTorch names and shapes.

  python -m experiments.model_info --model dit --preset cosmos_2b [--keys]

Nothing is allocated: shapes come from ``jax.eval_shape``.
"""

import math

from absl import app, flags

from d4m_jax.export import upstream_names
from d4m_jax.models import dit, dit_config


def define_flags() -> None:
  """Registers the flags; only when run as a program, since other entry points (and the
  test process, which imports several of them) define flags of the same names."""
  flags.DEFINE_enum("model", "dit", ["dit"], "Which model family.")
  flags.DEFINE_string("preset", "cosmos_2b", f"One of {sorted(dit_config.PRESETS)}.")
  flags.DEFINE_bool("keys", False, "List every parameter as `name shape`, upstream naming.")


def main(argv):
  del argv
  cfg = dit_config.get_preset(flags.FLAGS.preset)
  _, abstract = dit.init_abstract(cfg)
  n = dit.param_count(abstract)
  mappings = upstream_names.dit_mappings(cfg)
  # The mapping must cover exactly our parameters; a mismatch is a bug worth failing loudly on.
  mapped = sum(math.prod(m.upstream_shape) for m in mappings)
  if mapped != n:
    raise SystemExit(f"internal error: mapped {mapped:,} parameters, model has {n:,}")
  print(f"{flags.FLAGS.model} {flags.FLAGS.preset}: {n:,} parameters ({len(mappings)} tensors)")
  if flags.FLAGS.keys:
    for m in mappings:
      print(f"{upstream_names.PREFIX}{m.upstream} {m.upstream_shape}")


if __name__ == "__main__":
  define_flags()
  app.run(main)
