"""Import the released Endo-FASt3r model (``best_weights_2025.zip``, unpacked) without PyTorch.

The folder holds one state dict per network, as the reference trainer saves them
(docs/adapters.md, Importing):

- ``depth_model.pth``: ``Endo_FASt3r_depth``: HF Depth Anything V2 keys (transformers 4.x hub
  naming) under ``model_depth.``; the query and value of every DINOv2 layer are
  ``Vector_MoRA(DoRA(Linear))``: ``{P}.base_layer.{weight_m,weight_v,bias,lora_A,lora_B}`` and
  the MoRA ``{P}.lora_A.weight``;
- ``pose.pth``: Reloc3rX: Reloc3r keys (no prefix) with the fused self-attention ``attn.qkv``
  of every encoder and decoder block wrapped the same way, and the trained axis-angle head
  under ``pose_head.``;
- ``position_encoder.pth`` + ``position.pth``, ``transform_encoder.pth`` + ``transform.pth``:
  AF-SfMLearner's layout (``weights/af_sfmlearner.py``).

Each adapted projection goes through :func:`adapters.convert_adapter_state`. Every key of a
file is mapped to a parameter or named in the error, with every parameter the file lacks and
every mismatched shape.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
import dataclasses
import os
from typing import Any

import numpy as np
from flax import traverse_util

from endofast3r_jax import adapters
from endofast3r_jax.weights import af_sfmlearner, common
from endofast3r_jax.weights import depth_anything as da_weights
from endofast3r_jax.weights import reloc3r as reloc3r_weights
from endofast3r_jax.weights.errors import CheckpointError

# The released files of each network, in the order its importer reads them.
RELEASED_FILES = {
    'depth': ('depth_model.pth',),
    'pose': ('pose.pth',),
    'optical_flow': ('position_encoder.pth', 'position.pth'),
    'appearance_flow': ('transform_encoder.pth', 'transform.pth'),
}
DEPTH_PREFIX = 'model_depth.'
_ADAPTER = f'/{adapters.ADAPTER}/'

Converted = tuple[dict[str, np.ndarray], dict[str, str], list[str]]


@dataclasses.dataclass(frozen=True)
class Naming:
  """How one released file names a network's parameters.

  ``projection``: the key prefix of an adapted projection's flat Flax path (``.../attn/qkv``);
  ``key``: the released key of a flat Flax leaf path (to name a missing one);
  ``convert``: the keys of the unadapted layers -> (flat Flax arrays, ``{Flax path: released
  key}``, the keys it cannot map).
  """
  projection: Callable[[str], str]
  key: Callable[[str], str]
  convert: Callable[[Mapping[str, np.ndarray]], Converted]


def released_suffixes(leaves: set[str]) -> dict[str, str]:
  """One adapted projection's Flax leaves (``kernel``, ``adapter/mora_m``, ...) -> the suffixes
  of their released keys: DoRA (``weight_v``, ...), ``Vector_MoRA`` around a Linear or a DoRA."""
  dora = 'adapter/magnitude_delta' in leaves
  mora = 'adapter/mora_m' in leaves
  if not (dora or mora):
    raise CheckpointError(f'adapter leaves {sorted(leaves)}: the reference releases only DoRA, '
                          'MoRA and DoMoRA layers')
  base = 'base_layer.' if mora else ''
  names = {'kernel': 'weight_v' if dora else 'weight', 'bias': 'bias'}
  if dora:
    names.update({'adapter/lora_a': 'lora_A', 'adapter/lora_b': 'lora_B',
                  'adapter/magnitude_delta': 'weight_m', 'adapter/bias_delta': 'bias'})
  suffixes = {leaf: base + name for leaf, name in names.items()}
  if mora:
    suffixes['adapter/mora_m'] = 'lora_A.weight'
  return suffixes


def _adapted_projections(flat_template: Mapping[str, Any]) -> dict[str, set[str]]:
  """``{projection path: its leaves relative to it}`` of every projection with an adapter."""
  projections = {k.split(_ADAPTER)[0] for k in flat_template if _ADAPTER in k}
  return {p: {k[len(p) + 1:] for k in flat_template if k.startswith(p + '/')}
          for p in projections}


def _listing(title: str, items: list[str], limit: int = 12) -> list[str]:
  """``['title (n): a, b, ... (+k more)']``, or none for no items."""
  items = sorted(set(items))
  if not items:
    return []
  more = f', ... (+{len(items) - limit} more)' if len(items) > limit else ''
  return [f'{title} ({len(items)}): {", ".join(items[:limit])}{more}']


def fill_released(template: Mapping[str, Any], state: Mapping[str, np.ndarray], naming: Naming,
                  source: str) -> dict[str, Any]:
  """A params tree shaped like ``template`` from one released state dict.

  Raises CheckpointError naming every released key that maps to no parameter, every parameter
  the file lacks (by its released key) and every shape that differs from the model's (the
  released key, its Flax path and both shapes in the Flax layout).
  """
  flat = traverse_util.flatten_dict(dict(template), sep='/')
  converted: dict[str, np.ndarray] = {}
  origin: dict[str, str] = {}
  missing, unexpected, inconsistent, claimed = [], [], [], set()
  for proj, leaves in _adapted_projections(flat).items():
    prefix = naming.projection(proj)
    suffixes = released_suffixes(leaves)
    expected = {f'{prefix}.{s}' for s in suffixes.values()}
    own = {k for k in state if k.startswith(prefix + '.')}
    claimed |= own
    missing += sorted(expected - own)
    unexpected += sorted(own - expected)
    if own != expected:
      continue
    try:
      converted.update(adapters.convert_adapter_state({k: state[k] for k in own}, prefix, proj))
    except CheckpointError as e:
      inconsistent.append(str(e))
      continue
    origin.update({f'{proj}/{leaf}': f'{prefix}.{s}' for leaf, s in suffixes.items()})
  rest, rest_origin, unmapped = naming.convert({k: v for k, v in state.items() if k not in claimed})
  converted.update(rest)
  origin.update(rest_origin)
  unexpected += unmapped + [origin[k] for k in converted if k not in flat]
  adapted = tuple(p + '/' for p in _adapted_projections(flat))
  missing += [naming.key(k) for k in flat if k not in converted and not k.startswith(adapted)]
  mismatched = [f'{origin[k]} -> {k}: file {tuple(v.shape)} vs model {tuple(np.shape(flat[k]))}'
                for k, v in converted.items()
                if k in flat and tuple(v.shape) != tuple(np.shape(flat[k]))]
  problems = (_listing('unexpected keys', unexpected) + _listing('missing keys', missing)
              + _listing('shape mismatches', mismatched + inconsistent))
  if problems:
    raise CheckpointError(f'{source}: does not match the model; ' + '; '.join(problems))
  return common.fill_params(template, converted, source)


# ----------------------------------------------------------------------------- depth


def _depth_projection(path: str) -> str:
  return DEPTH_PREFIX + da_weights.checkpoint_key(path + '/kernel', 'hf')[:-len('.weight')]


def _depth_key(path: str) -> str:
  return DEPTH_PREFIX + da_weights.checkpoint_key(path, 'hf')


def _convert_depth(state: Mapping[str, np.ndarray]) -> Converted:
  """The HF hub naming under ``model_depth.`` (the unused refinenet4 unit is dropped)."""
  outside = [k for k in state if not k.startswith(DEPTH_PREFIX)]
  inner = {k[len(DEPTH_PREFIX):]: v for k, v in state.items() if k.startswith(DEPTH_PREFIX)}
  unmapped = da_weights.unmatched_keys(inner, 'hf')
  known = {k: v for k, v in inner.items() if k not in set(unmapped)}
  if not known:
    return {}, {}, outside + [DEPTH_PREFIX + k for k in unmapped]
  converted, origin = da_weights.convert_depth_anything_state_dict(known)
  origin = {k: DEPTH_PREFIX + v for k, v in origin.items()}
  return converted, origin, outside + [DEPTH_PREFIX + k for k in unmapped]


DEPTH_NAMING = Naming(_depth_projection, _depth_key, _convert_depth)


# ----------------------------------------------------------------------------- pose


def _pose_projection(path: str) -> str:
  return reloc3r_weights.torch_name(path + '/kernel')[:-len('.weight')]


def _convert_pose(state: Mapping[str, np.ndarray]) -> Converted:
  converted = reloc3r_weights.convert_reloc3r_state_dict(state)
  return converted, {k: reloc3r_weights.torch_name(k) for k in converted}, []


POSE_NAMING = Naming(_pose_projection, reloc3r_weights.torch_name, _convert_pose)


# ----------------------------------------------------------------------------- all four


def released_file_problems(flag: str, folder: str) -> list[str]:
  """``folder`` must be a folder holding every released file (each missing one is named)."""
  if not os.path.isdir(folder):
    return [f'{flag}: {folder} is not a folder']
  return [f'{flag}: {os.path.join(folder, name)} not found (the released folder holds '
          f'{", ".join(n for names in RELEASED_FILES.values() for n in names)})'
          for names in RELEASED_FILES.values() for name in names
          if not os.path.isfile(os.path.join(folder, name))]


def load_released(template: Mapping[str, Any], folder: str) -> dict[str, dict]:
  """``{'params', 'batch_stats'}`` of the four networks, shaped like ``template``, from the
  released files in ``folder`` (numpy arrays)."""
  problems = released_file_problems('weights folder', folder)
  if problems:
    raise CheckpointError('\n'.join(problems))
  path = {name: os.path.join(folder, name) for names in RELEASED_FILES.values() for name in names}
  params, stats = dict(template['params']), dict(template['batch_stats'])
  for network, naming in (('depth', DEPTH_NAMING), ('pose', POSE_NAMING)):
    (name,) = RELEASED_FILES[network]
    params[network] = fill_released(template['params'][network],
                                    common.read_state_dict(path[name]), naming, path[name])
  for network in ('optical_flow', 'appearance_flow'):
    encoder, decoder = (path[n] for n in RELEASED_FILES[network])
    flow = af_sfmlearner.fill_flow_net(
        {'params': template['params'][network], 'batch_stats': template['batch_stats'][network]},
        encoder, decoder, network)
    params[network], stats[network] = flow['params'], flow['batch_stats']
  return {'params': params, 'batch_stats': stats}
