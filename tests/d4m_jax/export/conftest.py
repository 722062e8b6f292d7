"""Shared helpers of the interop tests."""

import pytest
from safetensors.numpy import save_file

from d4m_jax.export import convert, families


@pytest.fixture
def import_error(tmp_path):
  """``(state_dict, family, cfg) -> (message, path)`` of the error importing it from safetensors."""

  def run(state_dict, family, cfg):
    path = tmp_path / "bad.safetensors"
    save_file(state_dict, str(path))
    with pytest.raises(families.StateDictError) as e:
      convert.import_params(path, family, cfg)
    return str(e.value), path

  return run
