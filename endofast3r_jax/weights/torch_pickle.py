"""Read PyTorch ``.pth`` checkpoints into numpy without PyTorch and without running their code.

A ``torch.save`` file is a zip archive: ``<name>/data.pkl`` holds a pickle whose tensors point,
through ``persistent_load``, at raw storages ``<name>/data/<key>``. The unpickler here rebuilds
tensors as numpy arrays and allows only the handful of globals a state dict needs. Any other
global (``os.system``, ``builtins.eval``, ...) raises :class:`UnsafeCheckpointError` before it is
called, so a hostile file never runs code.
"""

from __future__ import annotations

import collections
import io
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from endofast3r_jax.weights.errors import CheckpointError, UnsafeCheckpointError

_STORAGE_DTYPES = {
    'FloatStorage': np.float32,
    'DoubleStorage': np.float64,
    'HalfStorage': np.float16,
    'BFloat16Storage': 'bfloat16',
    'LongStorage': np.int64,
    'IntStorage': np.int32,
    'ShortStorage': np.int16,
    'CharStorage': np.int8,
    'ByteStorage': np.uint8,
    'BoolStorage': np.bool_,
}


class _StorageType:
  def __init__(self, name: str):
    self.name = name


def _bfloat16_to_float32(raw: bytes) -> np.ndarray:
  bits = np.frombuffer(raw, dtype=np.uint16).astype(np.uint32) << 16
  return bits.view(np.float32)


def _rebuild_tensor(storage: np.ndarray, offset: int, size, stride, *_unused) -> np.ndarray:
  if not size:
    return storage[offset:offset + 1].reshape(()).copy()
  itemsize = storage.dtype.itemsize
  view = np.lib.stride_tricks.as_strided(
      storage[offset:], shape=tuple(size), strides=tuple(s * itemsize for s in stride))
  return np.ascontiguousarray(view)


def _rebuild_parameter(data: np.ndarray, *_unused) -> np.ndarray:
  return data


def _numpy_scalar(dtype: np.dtype, data: bytes) -> np.generic:
  return np.frombuffer(data, dtype=dtype)[0]


class _Namespace(dict):
  """Stands in for ``argparse.Namespace`` (DUSt3R-style checkpoints store their args)."""

  def __setstate__(self, state: dict) -> None:
    self.update(state)


_SAFE_GLOBALS = {
    ('collections', 'OrderedDict'): collections.OrderedDict,
    ('torch._utils', '_rebuild_tensor_v2'): _rebuild_tensor,
    ('torch._utils', '_rebuild_tensor'): _rebuild_tensor,
    ('torch._utils', '_rebuild_parameter'): _rebuild_parameter,
    ('argparse', 'Namespace'): _Namespace,
    ('builtins', 'set'): set,
    ('builtins', 'slice'): slice,
    ('numpy.core.multiarray', 'scalar'): _numpy_scalar,
    ('numpy._core.multiarray', 'scalar'): _numpy_scalar,
    ('numpy', 'dtype'): np.dtype,
}


class _RestrictedUnpickler(pickle.Unpickler):

  def __init__(self, file, archive: zipfile.ZipFile, prefix: str, path: Path):
    super().__init__(file)
    self._archive = archive
    self._prefix = prefix
    self._path = path
    self._storages: dict[str, np.ndarray] = {}

  def find_class(self, module: str, name: str) -> Any:
    if module == 'torch' and name in _STORAGE_DTYPES:
      return _StorageType(name)
    if module == 'torch' and name == 'Size':
      return tuple
    found = _SAFE_GLOBALS.get((module, name))
    if found is None:
      raise UnsafeCheckpointError(
          f'{self._path}: refusing to load global {module}.{name}; a checkpoint may only '
          'hold tensors and containers (the file may be hostile or not a state dict)')
    return found

  def persistent_load(self, pid: Any) -> np.ndarray:
    if not (isinstance(pid, tuple) and pid and pid[0] == 'storage'):
      raise UnsafeCheckpointError(f'{self._path}: unknown persistent id {pid!r}')
    _, storage_type, key, _location, _numel = pid
    if key not in self._storages:
      member = f'{self._prefix}/data/{key}'
      try:
        raw = self._archive.read(member)
      except KeyError as e:
        raise CheckpointError(f'{self._path}: storage {member} is missing') from e
      dtype = _STORAGE_DTYPES[storage_type.name]
      self._storages[key] = (_bfloat16_to_float32(raw) if dtype == 'bfloat16'
                             else np.frombuffer(raw, dtype=dtype))
    return self._storages[key]


def load_pth(path: str | Path) -> Any:
  """Unpickle a ``torch.save`` zip file; tensors come back as numpy arrays."""
  path = Path(path)
  if not path.is_file():
    raise CheckpointError(f'{path}: checkpoint file not found')
  if not zipfile.is_zipfile(path):
    raise CheckpointError(
        f'{path}: not a torch zip checkpoint (legacy pre-1.6 pickles are not supported; '
        're-save it with torch.save(obj, path) in a recent PyTorch)')
  with zipfile.ZipFile(path) as archive:
    pickles = [n for n in archive.namelist() if n.endswith('/data.pkl')]
    if len(pickles) != 1:
      raise CheckpointError(f'{path}: expected one data.pkl in the archive, found {pickles}')
    prefix = pickles[0][:-len('/data.pkl')]
    data = io.BytesIO(archive.read(pickles[0]))
    try:
      return _RestrictedUnpickler(data, archive, prefix, path).load()
    except (UnsafeCheckpointError, CheckpointError):
      raise
    except Exception as e:  # a truncated or corrupt pickle stream
      raise CheckpointError(f'{path}: cannot read the checkpoint pickle: {e}') from e
