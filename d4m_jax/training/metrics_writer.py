"""Scalar metrics to TensorBoard event files and one-line console progress.

Only process 0 writes (``jax.process_index() == 0``); on other processes every
method is a no-op, so the train loop can call them unconditionally. Values may
be jax arrays: they are fetched with one ``jax.device_get`` per call, which is a
device sync, so call at the logging interval rather than every step.

A progress line reads, for example::

  step 500/1000 | loss 0.1235 | lr 2.589e-05 | grad_norm 0.876 | 3.21 steps/s | eta 2m36s

``read_scalars`` parses event files back (TFRecord framing + the ``Event``
proto bundled with tensorboardX), so tests and scripts need no TensorFlow.
"""

from __future__ import annotations

import glob
import math
import os
import struct
import time
from typing import Any, Callable, Mapping, Sequence

import jax
import numpy as np
from absl import logging

DEFAULT_CONSOLE_KEYS = ("train/loss", "train/lr", "train/grad_norm")


def format_duration(seconds: float) -> str:
  """``3725.0 -> '1h02m05s'``, ``95 -> '1m35s'``, ``7 -> '7s'``."""
  seconds = int(round(seconds))
  h, rem = divmod(seconds, 3600)
  m, s = divmod(rem, 60)
  if h:
    return f"{h}h{m:02d}m{s:02d}s"
  if m:
    return f"{m}m{s:02d}s"
  return f"{s}s"


def _to_float(name: str, value: Any) -> float:
  arr = np.asarray(value)
  if arr.size != 1:
    raise ValueError(f"metric {name!r} must be a scalar, got shape {arr.shape}")
  return float(arr.reshape(()))


class MetricsWriter:
  """TensorBoard scalars + console progress lines, written by process 0 only."""

  def __init__(
    self,
    logdir: str | os.PathLike | None,
    *,
    total_steps: int | None = None,
    console_keys: Sequence[str] = DEFAULT_CONSOLE_KEYS,
    log_fn: Callable[[str], None] | None = None,
    clock: Callable[[], float] = time.perf_counter,
    flush_secs: int = 30,
    enabled: bool | None = None,
  ):
    """Creates the writer (and ``logdir``) on process 0.

    Args:
      logdir: directory for event files; None writes console lines only.
      total_steps: enables ``step i/N`` and the ETA in progress lines.
      console_keys: metrics shown in progress lines (by the part after the last
        "/"), in this order, when present.
      log_fn: where progress lines go; default ``absl.logging.info``.
      clock: seconds, monotonic (injectable for tests).
      flush_secs: tensorboardX background flush period.
      enabled: override the ``process_index() == 0`` rule (tests).
    """
    self._enabled = (jax.process_index() == 0) if enabled is None else bool(enabled)
    self._total = total_steps
    self._keys = tuple(console_keys)
    self._log = log_fn or logging.info
    self._clock = clock
    self._last: tuple[int, float] | None = None
    self._writer = None
    if self._enabled and logdir is not None:
      # Imported lazily: non-zero processes never need it.
      import tensorboardX

      os.makedirs(os.fspath(logdir), exist_ok=True)
      self._writer = tensorboardX.SummaryWriter(os.fspath(logdir), flush_secs=flush_secs)

  @property
  def enabled(self) -> bool:
    return self._enabled

  def write_scalars(self, step: int, scalars: Mapping[str, Any]) -> None:
    """Adds each scalar to the event file at ``step``.

    Raises:
      ValueError: a value is not a scalar (names the metric).
    """
    if not self._enabled or self._writer is None:
      return
    host = jax.device_get(dict(scalars))
    for name, value in host.items():
      self._writer.add_scalar(name, _to_float(name, value), int(step))

  def format_progress(
    self, step: int, scalars: Mapping[str, Any], steps_per_sec: float | None
  ) -> str:
    """The console line for ``step`` (pure; see the module docstring)."""
    keys = [k for k in self._keys if k in scalars]
    host = jax.device_get({k: scalars[k] for k in keys})  # Comes back key-sorted.
    head = f"step {step}/{self._total}" if self._total else f"step {step}"
    short = [k.rsplit("/", 1)[-1] for k in keys]
    # Short names unless two shown metrics share one (train/loss vs eval/loss).
    labels = [k if short.count(n) > 1 else n for k, n in zip(keys, short)]
    parts = [head] + [f"{n} {_to_float(k, host[k]):.4g}" for k, n in zip(keys, labels)]
    if steps_per_sec is not None and steps_per_sec > 0 and math.isfinite(steps_per_sec):
      parts.append(f"{steps_per_sec:.3g} steps/s")
      if self._total:
        parts.append(f"eta {format_duration(max(self._total - step, 0) / steps_per_sec)}")
    return " | ".join(parts)

  def log_progress(self, step: int, scalars: Mapping[str, Any]) -> str | None:
    """Logs a progress line; steps/s is measured since the previous call.

    Returns:
      The line (None on non-zero processes). The first call has no rate.
    """
    if not self._enabled:
      return None
    now = self._clock()
    rate = None
    if self._last is not None and now > self._last[1] and step > self._last[0]:
      rate = (step - self._last[0]) / (now - self._last[1])
    self._last = (int(step), now)
    line = self.format_progress(step, scalars, rate)
    self._log(line)
    return line

  def write(self, step: int, scalars: Mapping[str, Any]) -> str | None:
    """``write_scalars`` then ``log_progress``; returns the line."""
    self.write_scalars(step, scalars)
    return self.log_progress(step, scalars)

  def flush(self) -> None:
    if self._writer is not None:
      self._writer.flush()

  def close(self) -> None:
    if self._writer is not None:
      self._writer.close()
      self._writer = None

  def __enter__(self) -> "MetricsWriter":
    return self

  def __exit__(self, *exc) -> None:
    self.close()


def read_scalars(logdir: str | os.PathLike) -> dict[str, list[tuple[int, float]]]:
  """Reads every scalar from the event files in ``logdir``.

  Args:
    logdir: a directory containing ``events.out.tfevents.*`` files.

  Returns:
    tag -> [(step, value), ...] in file order.

  Raises:
    FileNotFoundError: no event file in ``logdir``.
    ValueError: a file is truncated (names the file and byte offset).
  """
  from tensorboardX.proto import event_pb2

  files = sorted(glob.glob(os.path.join(os.fspath(logdir), "events.out.tfevents.*")))
  if not files:
    raise FileNotFoundError(f"no events.out.tfevents.* file in {logdir}")
  out: dict[str, list[tuple[int, float]]] = {}
  for path in files:
    with open(path, "rb") as f:
      data = f.read()
    pos = 0
    # TFRecord framing: uint64 length, uint32 length-crc, payload, uint32 crc.
    while pos < len(data):
      if pos + 12 > len(data):
        raise ValueError(f"{path}: truncated record header at byte {pos}")
      (length,) = struct.unpack("<Q", data[pos : pos + 8])
      start, end = pos + 12, pos + 12 + length
      if end + 4 > len(data):
        raise ValueError(f"{path}: truncated record at byte {pos} (length {length})")
      event = event_pb2.Event()
      event.ParseFromString(data[start:end])
      for value in event.summary.value:
        if value.HasField("simple_value"):
          out.setdefault(value.tag, []).append((int(event.step), float(value.simple_value)))
      pos = end + 4
  return out
