"""Import Reloc3r checkpoints (``Reloc3r-{224,512}.pth``, HF ``model.safetensors``) without torch.

Key map (docs/pose.md, 606 keys): ``enc_blocks.{i}.*`` → ``enc_blocks_{i}/*``,
``dec_blocks.{i}.*`` → ``dec_blocks_{i}/*``, ``pose_head.res_conv.{j}.res_conv{k}`` →
``head/res_conv_{j}/res_conv{k}``, ``pose_head.more_mlps.{0,2}`` → ``head/more_mlps_{0,2}``;
Linear weights are transposed, Conv weights go OIHW → HWIO, LayerNorm ``weight`` → ``scale``.
As Endo-FASt3r's ``load_state_dict`` does, ``dec_blocks2.*`` replaces ``dec_blocks.*`` (a
DUSt3R-style file) and ``head4.*`` is renamed ``head.*``, which we read as the pose head.

``head='reloc3rx'`` discards the checkpoint's head and keeps the new head's fresh init (the
reference builds a new ``PoseHead`` after loading); adapter parameters are always fresh.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from endofast3r_jax.models.reloc3r import HEADS, Reloc3r
from endofast3r_jax.weights import common
from endofast3r_jax.weights.errors import CheckpointError

_log = logging.getLogger(__name__)
_LIST_INDEX = re.compile(r'(enc_blocks|dec_blocks|res_conv|more_mlps)\.(\d+)(?=\.|$)')
_HEAD_PREFIXES = ('pose_head.', 'head.')


def _apply_renames(sd: Mapping[str, np.ndarray], source: str | Path) -> dict[str, np.ndarray]:
  """``dec_blocks2`` over ``dec_blocks``, ``head4`` → ``head``, then one head prefix."""
  out = {k: v for k, v in sd.items() if not k.startswith('dec_blocks2')}
  for key, value in sd.items():
    if key.startswith('dec_blocks2'):
      out['dec_blocks' + key[len('dec_blocks2'):]] = value
  for key in [k for k in out if k.startswith('head4')]:
    out['head' + key[len('head4'):]] = out.pop(key)
  prefixes = {p for p in _HEAD_PREFIXES for k in out if k.startswith(p)}
  if len(prefixes) > 1:
    raise CheckpointError(f'{source}: the checkpoint holds two pose heads ({sorted(prefixes)})')
  return out


def flax_name(key: str, ndim: int) -> str:
  """The Flax path of a (renamed) torch key whose tensor has ``ndim`` dimensions."""
  module, _, leaf = key.rpartition('.')
  for prefix in _HEAD_PREFIXES:
    if module.startswith(prefix):
      module = 'head' + module[len(prefix) - 1:]
  module = _LIST_INDEX.sub(r'\1_\2', module).replace('.', '/')
  if leaf == 'weight':
    leaf = 'kernel' if ndim in (2, 4) else 'scale'  # Linear / Conv, else LayerNorm
  return f'{module}/{leaf}'


def _to_flax_layout(value: np.ndarray, path: str) -> np.ndarray:
  if not path.endswith('/kernel'):
    return value
  return common.conv(value) if value.ndim == 4 else common.linear(value)


def convert_reloc3r_state_dict(sd: Mapping[str, np.ndarray],
                               source: str | Path = '<state dict>') -> dict[str, np.ndarray]:
  """Flat torch Reloc3r state dict → flat Flax ``{'enc_blocks_0/attn/qkv/kernel': array}``."""
  converted = {}
  for key, value in _apply_renames(sd, source).items():
    value = np.asarray(value)
    path = flax_name(key, value.ndim)
    converted[path] = _to_flax_layout(value, path)
  return converted


def _placeholder(leaf: jax.ShapeDtypeStruct) -> np.ndarray:
  """A zero-memory array with the leaf's shape and dtype (``fill_params`` only reads those)."""
  return np.broadcast_to(np.zeros((), leaf.dtype), leaf.shape)


def _fresh_params(model: Reloc3r, rng: jax.Array, keep: Callable[[str], bool]) -> dict[str, Any]:
  """Initialise only the leaves ``keep`` selects (XLA drops the rest of the init)."""
  dummy = jnp.zeros((1, model.patch_size, model.patch_size, 3), jnp.float32)

  def init(key: jax.Array) -> dict[str, jax.Array]:
    flat = traverse_util.flatten_dict(model.init(key, dummy, dummy)['params'], sep='/')
    return {k: v for k, v in flat.items() if keep(k)}

  return jax.jit(init)(rng)


def load_reloc3r(path: str | Path, head: str = 'reloc3r', *, strict: bool = True, seed: int = 0,
                 **overrides: Any) -> tuple[Reloc3r, dict[str, Any]]:
  """Build Reloc3r (or Reloc3rX with ``head='reloc3rx'``) and fill it from a checkpoint file.

  ``path`` is ``Reloc3r-{224,512}.pth`` (plain or under ``'model'``) or HF ``model.safetensors``;
  ``overrides`` are :class:`Reloc3r` fields (``dtype``, ``remat``, adapters, sizes).
  """
  if head not in HEADS:
    raise ValueError(f'unknown Reloc3r head {head!r}; expected one of {HEADS}')
  model = Reloc3r(head=head, **overrides)
  variables = reloc3r_variables_from_state_dict(model, common.read_state_dict(path), path,
                                                strict=strict, seed=seed)
  return model, variables


def reloc3r_variables_from_state_dict(model: Reloc3r, sd: Mapping[str, np.ndarray],
                                      source: str | Path = '<state dict>', *, strict: bool = True,
                                      seed: int = 0) -> dict[str, Any]:
  """``{'params': ...}`` for ``model`` from a flat torch Reloc3r state dict.

  Missing, unexpected and mis-shaped keys raise :class:`CheckpointError` naming them; with
  ``strict=False`` unexpected keys (e.g. a DUSt3R file's ``downstream_head*``) are logged and
  dropped instead. Fresh leaves (the reloc3rx head, adapters) are initialised from ``seed``.
  """
  converted = convert_reloc3r_state_dict(sd, source)

  def fresh(k: str) -> bool:
    return '/adapter/' in k or (model.head == 'reloc3rx' and k.startswith('head/'))

  if model.head == 'reloc3rx':
    dropped = [k for k in converted if k.startswith('head/')]
    if dropped:
      _log.info('%s: reloc3rx discards the checkpoint pose head (%d arrays) and keeps a fresh '
                   'one, as Endo-FASt3r does', source, len(dropped))
    converted = {k: v for k, v in converted.items() if not k.startswith('head/')}

  dummy = jax.ShapeDtypeStruct((1, model.patch_size, model.patch_size, 3), jnp.float32)
  shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0), dummy, dummy)['params']
  flat_shapes = traverse_util.flatten_dict(shapes, sep='/')
  if not strict:
    unexpected = sorted(k for k in converted if k not in flat_shapes)
    if unexpected:
      _log.warning('%s: ignoring %d unexpected keys: %s', source, len(unexpected),
                      ', '.join(unexpected))
      converted = {k: v for k, v in converted.items() if k in flat_shapes}

  fresh_leaves = (_fresh_params(model, jax.random.PRNGKey(seed), fresh)
                  if any(fresh(k) for k in flat_shapes) else {})
  template = {k: fresh_leaves[k] if k in fresh_leaves else _placeholder(v)
              for k, v in flat_shapes.items()}
  params = common.fill_params(traverse_util.unflatten_dict(template, sep='/'), converted, source,
                              allow_missing=fresh_leaves.keys())
  return {'params': jax.tree.map(jnp.asarray, params)}


_FLAX_LIST_INDEX = re.compile(r'(enc_blocks|dec_blocks|res_conv|more_mlps)_(\d+)(?=/|$)')


def torch_name(path: str) -> str:
  """The Reloc3r checkpoint key of a flat Flax path (the inverse of :func:`flax_name`)."""
  module, _, leaf = path.rpartition('/')
  if module == 'head' or module.startswith('head/'):
    module = 'pose_head' + module[len('head'):]
  module = _FLAX_LIST_INDEX.sub(r'\1.\2', module).replace('/', '.')
  return f'{module}.{"weight" if leaf in ("kernel", "scale") else leaf}'


def reloc3r_state_dict(params: Mapping[str, Any]) -> dict[str, np.ndarray]:
  """Reloc3r params -> a state dict in Reloc3r's naming and torch layouts (``Reloc3r-512.pth``).

  Adapter leaves have no place in an official file and are refused; export a plain model.
  """
  state = {}
  for path, value in traverse_util.flatten_dict(dict(params), sep='/').items():
    if '/adapter/' in path:
      raise CheckpointError(f'{path}: adapters are not part of a Reloc3r checkpoint')
    value = np.asarray(value)
    if path.endswith('/kernel'):
      value = value.transpose(3, 2, 0, 1) if value.ndim == 4 else value.T
    state[torch_name(path)] = np.ascontiguousarray(value)
  return state
