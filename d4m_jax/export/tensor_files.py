"""Reading and writing flat ``{name: tensor}`` files: safetensors, torch ``.pt`` and ``.npz``.

Reading goes through ``StateDictFile``, which lists names and shapes without loading data and
reads one tensor at a time: safetensors through ``safe_open`` (each ``get`` reads only that
tensor), ``.pt`` through ``torch.load(mmap=True)`` (the file is mapped, not read) and ``.npz``
lazily per member. Writing a safetensors file streams too: the header is built from the
declared shapes, then each tensor is produced, checked and written, so an exporter never holds
the whole upstream-layout model. Both writers are atomic (``d4m_jax.data.atomic``: a temporary
sibling, then ``os.replace``).

PyTorch is optional (``torch==2.13.0``): only ``.pt`` files need it, and a clear error says so
when it is missing.
"""

from __future__ import annotations

import json
import os
import struct
from typing import Any, Callable, Iterable, Iterator, Mapping

import ml_dtypes
import numpy as np

from d4m_jax.data import atomic

# NumPy dtype <-> safetensors dtype tag (the subset float checkpoints use, plus counters).
_ST_DTYPES = {
  np.dtype(t): tag for t, tag in (
    (np.float64, "F64"), (np.float32, "F32"), (np.float16, "F16"), (ml_dtypes.bfloat16, "BF16"),
    (np.int64, "I64"), (np.int32, "I32"), (np.int16, "I16"), (np.int8, "I8"), (np.uint8, "U8"),
    (np.bool_, "BOOL"),
  )
}
_ST_TAGS = {tag: dtype for dtype, tag in _ST_DTYPES.items()}
SUFFIXES = (".safetensors", ".pt", ".pth", ".npz")


def require_torch():
  """Imports torch, or raises an ImportError that says how to install the optional extra."""
  try:
    import torch  # pylint: disable=import-outside-toplevel
  except ImportError as e:
    raise ImportError(
      "PyTorch is needed to read or write .pt files but is not installed; install it "
      "(pip install torch==2.13.0, the optional 'torch' extra) or use .safetensors files"
    ) from e
  return torch


def write_safetensors(
  path: str | os.PathLike,
  specs: Mapping[str, tuple[tuple[int, ...], Any]],
  tensors: Iterable[tuple[str, np.ndarray]],
  metadata: Mapping[str, str] | None = None,
) -> str:
  """Streams tensors into a safetensors file, atomically.

  Args:
    path: the output file.
    specs: name -> (shape, dtype) of every tensor, in file order; becomes the header.
    tensors: yields ``(name, array)`` in the same order; each is written and dropped.
    metadata: string -> string entries for the header's ``__metadata__``.

  Returns:
    The absolute path written.

  Raises:
    ValueError: a produced tensor's name, shape or dtype differs from ``specs`` (nothing is
      left at ``path``), or a dtype safetensors cannot store.
  """
  header: dict[str, Any] = {}
  offset = 0
  for name, (shape, dtype) in specs.items():
    dtype = np.dtype(dtype)
    if dtype not in _ST_DTYPES:
      raise ValueError(f"{path}: tensor {name} has dtype {dtype}, which safetensors cannot store")
    size = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    header[name] = {"dtype": _ST_DTYPES[dtype], "shape": list(shape),
                    "data_offsets": [offset, offset + size]}
    offset += size
  if metadata:
    header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
  blob = json.dumps(header, separators=(",", ":")).encode()
  blob += b" " * (-len(blob) % 8)  # data starts 8-byte aligned, as safetensors itself writes
  path = os.path.abspath(os.fspath(path))
  expected = iter(specs.items())
  with atomic.atomic_path(path) as tmp:
    with open(tmp, "wb") as f:
      f.write(struct.pack("<Q", len(blob)))
      f.write(blob)
      for name, array in tensors:
        want_name, (shape, dtype) = next(expected, (None, (None, None)))
        array = np.asarray(array)
        if name != want_name or array.shape != tuple(shape) or array.dtype != np.dtype(dtype):
          raise ValueError(
            f"{path}: tensor {name} {array.shape} {array.dtype} does not match the header entry "
            f"{want_name} {tuple(shape) if shape is not None else None} {dtype}"
          )
        # A byte view: memoryviews of ml_dtypes arrays (bf16) are not supported.
        f.write(np.ascontiguousarray(array).reshape(-1).view(np.uint8).data)
      missing = [name for name, _ in expected]
      if missing:
        raise ValueError(
          f"{path}: {len(missing)} declared tensors were not produced: {missing[:5]}"
        )
  return path


def _to_torch(torch, array: np.ndarray):
  if array.dtype == ml_dtypes.bfloat16:  # torch.from_numpy has no bfloat16: reinterpret the bits
    return torch.from_numpy(array.view(np.int16)).view(torch.bfloat16)
  return torch.from_numpy(array)


def _from_torch(torch, tensor) -> np.ndarray:
  tensor = tensor.detach().cpu()
  if tensor.dtype == torch.bfloat16:
    return tensor.view(torch.int16).numpy().view(ml_dtypes.bfloat16)
  return tensor.numpy()


def write_torch(path: str | os.PathLike, tensors: Iterable[tuple[str, np.ndarray]]) -> str:
  """Writes ``{name: torch.Tensor}`` with ``torch.save``, atomically (bf16 stays bf16).

  ``torch.save`` needs the whole dict, so this holds one copy of every tensor (sharing memory
  with the NumPy arrays it was given).

  Raises:
    ImportError: torch is not installed.
  """
  torch = require_torch()
  state = {name: _to_torch(torch, np.ascontiguousarray(a)) for name, a in tensors}
  path = os.path.abspath(os.fspath(path))
  with atomic.atomic_path(path) as tmp:
    torch.save(state, tmp)
  return path


class StateDictFile:
  """A flat state-dict file opened for per-tensor reads.

  Example:
    with StateDictFile("model.pt") as f:
      shapes = f.shapes()           # name -> shape, no data read
      w = f.get("net.x_embedder.proj.1.weight")

  Attributes:
    path: the file.
    skipped: names whose value is not a tensor (e.g. transformer-engine ``_extra_state``
      blobs in ``.pt`` files); they are listed by ``shapes`` with shape None.
  """

  def __init__(self, path: str | os.PathLike, *, allow_pickle: bool = False):
    """Opens ``path`` by its suffix.

    Args:
      path: a ``.safetensors``, ``.pt`` / ``.pth`` or ``.npz`` file.
      allow_pickle: for ``.pt``, fall back to ``torch.load(weights_only=False)``, which runs
        the file's pickle code (released Cosmos files with transformer-engine ``_extra_state``
        need it). Only for files you trust.

    Raises:
      FileNotFoundError: no such file.
      ValueError: an unknown suffix, or a file that is not a flat name -> tensor mapping.
      ImportError: a ``.pt`` file without torch installed.
    """
    self.path = os.fspath(path)
    if not os.path.isfile(self.path):
      raise FileNotFoundError(f"state-dict file {self.path} does not exist")
    self._close: Callable[[], None] = lambda: None
    self.skipped: list[str] = []
    if self.path.endswith(".safetensors"):
      from safetensors import safe_open  # pylint: disable=import-outside-toplevel

      handle = safe_open(self.path, framework="np")
      self._keys = list(handle.offset_keys())  # file order; keys() is sorted
      self._shape = lambda k: tuple(handle.get_slice(k).get_shape())
      self._dtype = lambda k: _ST_TAGS.get(handle.get_slice(k).get_dtype())
      self._get = handle.get_tensor
      self.metadata = dict(handle.metadata() or {})
      self._close = lambda: handle.__exit__(None, None, None)
    elif self.path.endswith((".pt", ".pth")):
      self._open_torch(allow_pickle)
    elif self.path.endswith(".npz"):
      npz = np.load(self.path, allow_pickle=False)
      self._keys = list(npz.files)
      self._shape = lambda k: tuple(npz[k].shape)
      self._dtype = lambda k: npz[k].dtype
      self._get = lambda k: npz[k]
      self._close = npz.close
      self.metadata = {}
    else:
      raise ValueError(f"{self.path}: unsupported state-dict file; expected one of {SUFFIXES}")

  def _open_torch(self, allow_pickle: bool) -> None:
    torch = require_torch()
    try:
      state = torch.load(self.path, map_location="cpu", mmap=True, weights_only=True)
    except Exception as e:  # pylint: disable=broad-except
      if not allow_pickle:
        raise ValueError(
          f"{self.path}: torch.load(weights_only=True) failed ({type(e).__name__}: "
          f"{str(e).splitlines()[0][:200]}); if you trust the file, allow pickle loading "
          "(--allow_pickle / allow_pickle=True)"
        ) from e
      state = torch.load(self.path, map_location="cpu", mmap=True, weights_only=False)
    nested = isinstance(state, Mapping) and any(isinstance(v, Mapping) for v in state.values())
    if nested or not isinstance(state, Mapping) or not all(isinstance(k, str) for k in state):
      # e.g. a training checkpoint's {"model": {...}, "optim": {...}}: pass the inner dict's file.
      raise ValueError(
        f"{self.path}: expected a flat dict of name -> tensor, got {type(state).__name__}"
        + (f" with keys {list(state)[:5]}" if isinstance(state, Mapping) else "")
      )
    tensors = {k: v for k, v in state.items() if isinstance(v, torch.Tensor)}
    self.skipped = [k for k in state if k not in tensors]
    self._keys = list(state)
    self._shape = lambda k: tuple(tensors[k].shape) if k in tensors else None
    # The dtype of an empty slice: no data is touched.
    self._dtype = lambda k: (
      _from_torch(torch, tensors[k].reshape(-1)[:0]).dtype if k in tensors else None
    )
    self._get = lambda k: _from_torch(torch, tensors[k])
    self.metadata = {}

  def keys(self) -> list[str]:
    """Every name in the file, in file order."""
    return list(self._keys)

  def shapes(self) -> dict[str, tuple[int, ...] | None]:
    """name -> shape, without reading tensor data (None for a non-tensor entry)."""
    return {k: self._shape(k) for k in self._keys}

  def dtypes(self) -> dict[str, np.dtype | None]:
    """name -> NumPy dtype, without reading tensor data (None for a non-tensor entry)."""
    return {k: self._dtype(k) for k in self._keys}

  def get(self, key: str) -> np.ndarray:
    """Reads one tensor as a NumPy array (bf16 as ``ml_dtypes.bfloat16``).

    Raises:
      KeyError: no such name, or a non-tensor entry (names the file).
    """
    if key not in self._keys or key in self.skipped:
      raise KeyError(f"{self.path}: no tensor named {key!r}")
    return self._get(key)

  def items(self) -> Iterator[tuple[str, np.ndarray]]:
    """``(name, array)`` for every tensor entry, read one at a time."""
    for k in self._keys:
      if k not in self.skipped:
        yield k, self.get(k)

  def close(self) -> None:
    self._close()

  def __enter__(self) -> "StateDictFile":
    return self

  def __exit__(self, *exc) -> None:
    self.close()
