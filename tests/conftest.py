"""Test-wide JAX set-up: 8 fake CPU devices, and the XLA-CPU flag MJX needs.

Both flags must be in XLA_FLAGS before jax is first imported, so they are set
here at collection time (the Flax FSDP toy example does the same).
"""

import os

_FLAGS = (
  "--xla_force_host_platform_device_count=8",
  # MJX-JAX on a Panda arm is pathologically slow on XLA-CPU's fusion
  # emitters (shared/specs/mjx.md section 2); harmless for the DiT tests.
  "--xla_cpu_use_fusion_emitters=false",
)
_existing = os.environ.get("XLA_FLAGS", "")
os.environ["XLA_FLAGS"] = " ".join([_existing] + [f for f in _FLAGS if f.split("=")[0] not in _existing]).strip()

import pytest  # noqa: E402


def pytest_collection_modifyitems(config, items):
  import jax

  if any(d.platform == "gpu" for d in jax.devices()):
    return
  skip_gpu = pytest.mark.skip(reason="needs a CUDA GPU")
  for item in items:
    if "gpu" in item.keywords:
      item.add_marker(skip_gpu)


def pytest_configure(config):
  # Tests build the same jitted programs many times (each trainer run, each env); XLA's
  # persistent cache keys on the HLO, so repeats within a run load instead of recompiling.
  import tempfile

  import jax

  cache = os.environ.get("D4M_TEST_JAX_CACHE", os.path.join(tempfile.gettempdir(), "d4m_jax_test_cache"))
  jax.config.update("jax_compilation_cache_dir", cache)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
  # Entry points that tests run as subprocesses read the same settings from the environment.
  os.environ["JAX_COMPILATION_CACHE_DIR"] = cache
  os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"
