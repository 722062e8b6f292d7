"""Training pieces, generic over parameter pytrees (dicts, ``nnx.State``).

Modules (import them directly; nothing is re-exported so that importing one
does not pull in orbax or tensorboardX):

  schedules       the Cosmos / LDM lambda-linear lr schedule (optax-compatible).
  optimizer       ``OptimConfig``, ``make_optimizer`` (non-finite zeroing, clip,
                  AdamW, schedule), per-label optimizers, lr / grad-norm readout.
  ema             Cosmos power EMA of the parameters (fp32).
  checkpoint      orbax ``CheckpointManager`` wrapper, ``check_finite``.
  metrics_writer  TensorBoard scalars + console progress (process 0 only).
"""
