"""The streaming safetensors writer and the per-tensor state-dict reader."""

import io
import json
import struct
import sys

import ml_dtypes
import numpy as np
import pytest
from safetensors.numpy import load_file

from d4m_jax.export import tensor_files


def _tensors():
  rng = np.random.default_rng(0)
  return {
    "a.weight": rng.standard_normal((3, 5)).astype(np.float32),
    "b.bias": rng.standard_normal(7).astype(ml_dtypes.bfloat16),
    "c.count": np.array(3, np.int64),
    "d.empty": np.zeros((0, 4), np.float32),
  }


def test_streamed_file_is_standard_safetensors(tmp_path):
  t = _tensors()
  path = tmp_path / "x.safetensors"
  specs = {k: (v.shape, v.dtype) for k, v in t.items()}
  tensor_files.write_safetensors(path, specs, iter(t.items()), metadata={"format": "pt"})
  back = load_file(str(path))  # the reference reader parses our header and offsets
  assert list(t) == list(specs)
  for k, v in t.items():
    assert back[k].dtype == v.dtype and np.array_equal(back[k], v), k
  raw = path.read_bytes()
  n = struct.unpack("<Q", raw[:8])[0]
  header = json.loads(raw[8:8 + n])
  assert n % 8 == 0 and header["__metadata__"] == {"format": "pt"}
  assert header["b.bias"]["dtype"] == "BF16"
  assert len(raw) == 8 + n + sum(v.nbytes for v in t.values())  # no gaps, no trailing bytes
  with tensor_files.StateDictFile(path) as f:
    assert f.keys() == list(t) and f.shapes()["a.weight"] == (3, 5)
    assert np.array_equal(f.get("b.bias"), t["b.bias"])
    with pytest.raises(KeyError, match="no tensor named 'zzz'"):
      f.get("zzz")


def test_writer_refuses_a_tensor_unlike_its_header_and_leaves_no_file(tmp_path):
  t = _tensors()
  specs = {k: (v.shape, v.dtype) for k, v in t.items()}
  bad = dict(t, **{"b.bias": t["b.bias"].astype(np.float32)})
  path = tmp_path / "x.safetensors"
  with pytest.raises(ValueError, match=r"b.bias \(7,\) float32 does not match .* bfloat16"):
    tensor_files.write_safetensors(path, specs, iter(bad.items()))
  with pytest.raises(ValueError, match="1 declared tensors were not produced"):
    tensor_files.write_safetensors(path, specs, iter(list(t.items())[:3]))
  assert list(tmp_path.iterdir()) == []


def test_unknown_suffix_and_missing_file_are_named(tmp_path):
  with pytest.raises(FileNotFoundError, match="nope.pt does not exist"):
    tensor_files.StateDictFile(tmp_path / "nope.pt")
  (tmp_path / "w.bin").write_bytes(b"x")
  with pytest.raises(ValueError, match=r"w.bin: unsupported state-dict file"):
    tensor_files.StateDictFile(tmp_path / "w.bin")


def test_pt_reader_keeps_bf16_and_guards_pickled_entries(tmp_path):
  torch = pytest.importorskip("torch")
  sd = {"w": torch.randn(4, 3).bfloat16(), "n": torch.tensor(2)}
  plain = tmp_path / "plain.pt"
  torch.save(sd, plain)
  with tensor_files.StateDictFile(plain) as f:
    w = f.get("w")
    assert w.dtype == ml_dtypes.bfloat16
    assert np.array_equal(w.astype(np.float32), sd["w"].float().numpy())
  # transformer-engine modules store _extra_state as a BytesIO: not a tensor, and only loadable
  # by running the pickle, which must be asked for explicitly.
  te = tmp_path / "te.pt"
  torch.save(dict(sd, **{"norm._extra_state": io.BytesIO(b"te")}), te)
  with pytest.raises(ValueError, match="allow pickle loading"):
    tensor_files.StateDictFile(te)
  with tensor_files.StateDictFile(te, allow_pickle=True) as f:
    assert f.skipped == ["norm._extra_state"] and f.shapes()["norm._extra_state"] is None
    assert [k for k, _ in f.items()] == ["w", "n"]


def test_nested_pt_is_refused_with_its_keys(tmp_path):
  torch = pytest.importorskip("torch")
  path = tmp_path / "nested.pt"
  torch.save({"model": {"w": torch.zeros(1)}, "optim": {}}, path)
  with pytest.raises(ValueError, match=r"expected a flat dict of name -> tensor"):
    tensor_files.StateDictFile(path)


def test_missing_torch_gives_an_install_hint_before_anything_is_written(tmp_path, monkeypatch):
  from d4m_jax.export import convert, families
  from d4m_jax.models import dit_config

  monkeypatch.setitem(sys.modules, "torch", None)  # `import torch` now raises ImportError
  (tmp_path / "m.pt").write_bytes(b"not read")
  with pytest.raises(ImportError, match=r"pip install torch==2\.13\.0"):
    tensor_files.StateDictFile(tmp_path / "m.pt")
  cfg = dit_config.get_preset("tiny")
  with pytest.raises(ImportError, match="PyTorch is needed"):
    convert.export_params({}, families.DIT, cfg, tmp_path / "out" / "m.safetensors",
                          preset="tiny", pt=tmp_path / "out" / "m.pt")
  assert not (tmp_path / "out").exists()
