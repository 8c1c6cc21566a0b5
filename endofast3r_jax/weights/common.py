"""Reading state dicts from disk and matching them, key by key, against a Flax parameter tree.

Every importer in ``weights/`` follows the same three steps:
1. ``read_state_dict(path)`` gives a flat ``{torch_key: np.ndarray}`` (``.pth``, ``.bin``,
   ``.safetensors``), optionally unwrapped from a ``{'model': ...}`` container;
2. a family-specific function converts it to flat Flax paths ``{'a/b/kernel': array}``;
3. ``fill_params(template, converted, source)`` checks names and shapes and builds the tree.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from flax import traverse_util
from safetensors.numpy import load_file

from endofast3r_jax.weights.errors import CheckpointError
from endofast3r_jax.weights.torch_pickle import load_pth

StateDict = dict[str, np.ndarray]


def read_state_dict(path: str | Path, unwrap: Iterable[str] = ('model', 'state_dict')) -> StateDict:
  """Load a checkpoint file as a flat ``{key: array}`` dict, without PyTorch."""
  path = Path(path)
  if not path.is_file():
    raise CheckpointError(f'{path}: checkpoint file not found')
  if path.suffix == '.safetensors':
    try:
      return dict(load_file(str(path)))
    except Exception as e:
      raise CheckpointError(f'{path}: cannot read safetensors file: {e}') from e
  obj = load_pth(path)
  for key in unwrap:
    if isinstance(obj, Mapping) and key in obj and isinstance(obj[key], Mapping):
      obj = obj[key]
  if not isinstance(obj, Mapping):
    raise CheckpointError(f'{path}: expected a state dict, found {type(obj).__name__}')
  state = {}
  for key, value in obj.items():
    if isinstance(value, np.ndarray):
      state[str(key)] = value
  if not state:
    raise CheckpointError(f'{path}: the checkpoint holds no tensors')
  return state


def linear(weight: np.ndarray) -> np.ndarray:
  """torch Linear weight (out, in) -> Flax Dense kernel (in, out)."""
  return np.ascontiguousarray(weight.T)


def conv(weight: np.ndarray) -> np.ndarray:
  """torch Conv2d weight (O, I, kH, kW) -> Flax Conv kernel (kH, kW, I, O)."""
  return np.ascontiguousarray(weight.transpose(2, 3, 1, 0))


def conv_transpose(weight: np.ndarray) -> np.ndarray:
  """torch ConvTranspose2d weight (I, O, kH, kW) -> (kH, kW, I, O) for ``lax.conv_transpose``."""
  return np.ascontiguousarray(weight.transpose(2, 3, 0, 1))


def fill_params(template: Mapping[str, Any], converted: Mapping[str, np.ndarray], source: str | Path,
                allow_missing: Iterable[str] = ()) -> dict[str, Any]:
  """Build a parameter tree shaped like ``template`` from flat ``'a/b/c'`` arrays.

  Raises CheckpointError naming every missing, unexpected and shape-mismatched key.
  Leaves listed in ``allow_missing`` (flat paths) keep the template's value.
  """
  flat_template = traverse_util.flatten_dict(template, sep='/')
  allow_missing = set(allow_missing)
  missing = sorted(k for k in flat_template if k not in converted and k not in allow_missing)
  unexpected = sorted(k for k in converted if k not in flat_template)
  mismatched = sorted(
      f'{k}: checkpoint {tuple(converted[k].shape)} vs model {tuple(np.shape(flat_template[k]))}'
      for k in flat_template
      if k in converted and tuple(converted[k].shape) != tuple(np.shape(flat_template[k])))
  problems = []
  if missing:
    problems.append(f'missing keys ({len(missing)}): {_listing(missing)}')
  if unexpected:
    problems.append(f'unexpected keys ({len(unexpected)}): {_listing(unexpected)}')
  if mismatched:
    problems.append(f'shape mismatches ({len(mismatched)}): {_listing(mismatched)}')
  if problems:
    raise CheckpointError(f'{source}: checkpoint does not match the model; ' + '; '.join(problems))
  filled = {
      k: (np.asarray(converted[k], dtype=np.asarray(v).dtype) if k in converted else v)
      for k, v in flat_template.items()
  }
  return traverse_util.unflatten_dict(filled, sep='/')


def _listing(keys: list[str], limit: int = 12) -> str:
  shown = ', '.join(keys[:limit])
  return shown + (f', ... (+{len(keys) - limit} more)' if len(keys) > limit else '')
