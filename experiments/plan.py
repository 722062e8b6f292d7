"""Per-GPU memory plan of a world-model training run, without a GPU.

  python -m experiments.plan --preset cosmos_14b --devices 32              # CP 2, FSDP 16
  python -m experiments.plan --preset cosmos_14b --devices 32 --cp 8 --remat full,save_attention
  python -m experiments.plan --scale_preset cosmos_2b_8gpu                 # an adapt preset
  python -m experiments.plan --preset cosmos_2b --devices 1 --batch 1 --mu_dtype bfloat16

Prints the mesh, the device's share of the batch and tokens, and one markdown table of GiB per
device (parameters, AdamW moments, EMA, gradients, saved activations, one block's working set,
total, headroom) with one column per remat policy. The model is traced abstractly
(``jax.eval_shape``): nothing is allocated, so the 14B plan runs on a laptop in seconds. See
``d4m_jax/training/memory_plan.py`` for what each row counts and ``docs/scale_out.md`` for how
the numbers compare with compiled programs and a measured H100 run.
"""

from __future__ import annotations

import argparse
import sys

from d4m_jax.models import dit_config
from d4m_jax.training import memory_plan as mp
from experiments.configs import presets_scale


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(
    prog="python -m experiments.plan", description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  p.add_argument("--preset", default="cosmos_14b", help="DiT preset (d4m_jax.models.dit_config)")
  p.add_argument("--scale_preset", default="",
                 help="take model, devices, CP, batch, remat from one of "
                 f"{sorted(presets_scale.PRESETS)}")
  p.add_argument("--devices", type=int, default=8, help="GPUs in the run")
  p.add_argument("--cp", type=int, default=2, help="context-parallel size (paper: 2)")
  p.add_argument("--tp", type=int, default=1, help="tensor-parallel size")
  p.add_argument("--data", type=int, default=1, help="pure data-parallel replicas")
  p.add_argument("--remat", default="save_attention", help="comma-separated remat policies")
  p.add_argument("--batch", type=int, default=0, help="global batch (default: 1 clip per DP rank)")
  p.add_argument("--frames", type=int, default=24, help="latent frames T (93 video frames)")
  p.add_argument("--height", type=int, default=54, help="latent height H (480p)")
  p.add_argument("--width", type=int, default=96, help="latent width W (16:9)")
  p.add_argument("--text_tokens", type=int, default=512)
  p.add_argument("--mu_dtype", default="", help="AdamW first-moment dtype ('' = fp32)")
  p.add_argument("--no_ema", action="store_true", help="plan without the fp32 EMA copy")
  p.add_argument("--attention", default="cudnn", choices=("cudnn", "xla"))
  p.add_argument("--capacity_gib", type=float, default=80.0, help="device memory for headroom")
  args = p.parse_args(argv)
  if args.scale_preset:
    s = presets_scale.get_preset(args.scale_preset)
    args.preset, args.devices, args.cp, args.tp, args.data = s.model, s.devices, s.context, 1, 1
    args.batch, args.remat, args.mu_dtype = s.batch, s.remat, s.mu_dtype
  return args


def plan_table(args: argparse.Namespace) -> str:
  """The header lines and markdown table for ``args``.

  Raises:
    ValueError: a device count the mesh sizes do not divide, or a bad latent size / policy.
  """
  mesh = mp.mesh_for(args.devices, context=args.cp, tensor=args.tp, data=args.data)
  batch = args.batch or mesh["data"] * mesh["fsdp"]
  workload = mp.Workload(batch, args.frames, args.height, args.width, args.text_tokens)
  policies = [r.strip() for r in args.remat.split(",") if r.strip()]
  plans = []
  for remat in policies:
    cfg = dit_config.get_preset(args.preset, remat_policy=remat)
    plans.append(mp.plan_memory(
      cfg, mesh, workload, mu_dtype=args.mu_dtype or None, use_ema=not args.no_ema,
      attention_impl=args.attention,
    ))
  first = plans[0]
  lines = [
    f"{args.preset}: {first.num_params / 1e9:.2f}B parameters on {args.devices} devices, mesh "
    + " x ".join(f"{k} {v}" for k, v in first.mesh.items()),
    f"global batch {batch}, latent {args.frames} x {args.height} x {args.width}, "
    f"{args.text_tokens} text tokens -> per device {first.local_batch} clip(s) x "
    f"{first.local_tokens:,} tokens; Adam mu {args.mu_dtype or 'float32'}, "
    f"EMA {'off' if args.no_ema else 'on'}, attention {args.attention}",
    "",
    "| GiB per device | " + " | ".join(policies) + " |",
    "|---|" + "---|" * len(policies),
  ]
  for i, (name, _) in enumerate(first.rows()):
    cells = " | ".join(f"{p.rows()[i][1] / mp.GIB:.2f}" for p in plans)
    lines.append(f"| {name} | {cells} |")
  left = [args.capacity_gib - p.total / mp.GIB for p in plans]
  lines.append(
    f"| headroom on {args.capacity_gib:g} GiB | "
    + " | ".join(f"{x:.2f}" + (" (does not fit)" if x < 0 else "") for x in left) + " |"
  )
  return "\n".join(lines)


def main(argv=None) -> int:
  args = parse_args(argv)
  try:
    print(plan_table(args))
  except (ValueError, KeyError) as e:
    print(f"experiments.plan: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
