"""Import Depth Anything V2 checkpoints into the Flax ``DepthAnythingV2`` tree, without PyTorch.

Three namings map to one tree (``backbone/``, ``neck/``, ``head/``):

- ``original``: ``depth_anything_v2_vit{s,b,l}.pth`` (``pretrained.*``, ``depth_head.*``), with a
  fused ``attn.qkv`` that is split into query/key/value rows [0:D], [D:2D], [2D:3D];
- ``hf``: ``Depth-Anything-V2-{Small,Base,Large}-hf`` safetensors (``backbone.*``, ``neck.*``,
  ``head.*``, attention as ``attention.attention.{query,key,value}`` / ``attention.output.dense``);
- ``hf`` as a transformers >= 5 in-memory ``state_dict()`` (``attention.{q,k,v,o}_proj``).

The deepest fusion block's first residual unit (``refinenet4.resConfUnit1`` /
``fusion_stage.layers.0.residual_layer1``) is in every checkpoint but never used by the forward
pass, so its keys are dropped as known-unused; any other key the model does not have is an error.
Every problem is reported by checkpoint key name (``CheckpointError``).
"""

from __future__ import annotations

import dataclasses
import functools
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from endofast3r_jax.models.depth_anything import DepthAnythingV2, build_depth_anything
from endofast3r_jax.models.dinov2 import VARIANTS
from endofast3r_jax.weights import common
from endofast3r_jax.weights.errors import CheckpointError

_QKV = ('query', 'key', 'value')


@dataclasses.dataclass(frozen=True)
class _Rule:
  """One checkpoint key template <-> one Flax path template, with the layout conversion.

  Fields in braces match digits, except ``{qkv}`` (query|key|value). ``kind`` is ``copy``,
  ``linear``, ``conv``, ``conv_transpose`` or ``qkv`` (a fused weight split in three; its Flax
  template carries a ``{qkv}`` field the checkpoint key lacks).
  """
  torch: str
  flax: str
  kind: str = 'copy'

  @functools.cached_property
  def torch_regex(self) -> re.Pattern:
    return _template_regex(self.torch)

  @functools.cached_property
  def flax_regex(self) -> re.Pattern:
    return _template_regex(self.flax)

  def match_torch(self, key: str) -> dict[str, str] | None:
    m = self.torch_regex.match(key)
    return m.groupdict() if m else None

  def match_flax(self, key: str) -> dict[str, str] | None:
    m = self.flax_regex.match(key)
    return m.groupdict() if m else None


def _template_regex(template: str) -> re.Pattern:
  def field(name: str) -> str:
    return f'(?P<{name}>query|key|value)' if name == 'qkv' else f'(?P<{name}>\\d+)'

  parts = re.split(r'\{(\w+)\}', template)  # odd entries are field names
  return re.compile(''.join(field(p) if i % 2 else re.escape(p) for i, p in enumerate(parts))
                    + r'\Z')


def _weight_bias(torch: str, flax: str, kind: str) -> list[_Rule]:
  """weight -> kernel (converted by ``kind``) and bias -> bias."""
  return [_Rule(f'{torch}.weight', f'{flax}/kernel', kind), _Rule(f'{torch}.bias', f'{flax}/bias')]


def _norm(torch: str, flax: str) -> list[_Rule]:
  return [_Rule(f'{torch}.weight', f'{flax}/scale'), _Rule(f'{torch}.bias', f'{flax}/bias')]


def _neck_and_head(projects, resize, layer_rn, fusion_proj, fusion_unit, head) -> list[_Rule]:
  rules = []
  for i in range(4):
    rules += _weight_bias(projects.format(i=i), f'neck/projects_{i}', 'conv')
    rules.append(_Rule(layer_rn.format(i=i, m=i + 1), f'neck/layer_rn_{i}/kernel', 'conv'))
  for i, kind in ((0, 'conv_transpose'), (1, 'conv_transpose'), (3, 'conv')):
    rules += _weight_bias(resize.format(i=i), f'neck/resize_{i}', kind)
  for j in range(4):
    rules += _weight_bias(fusion_proj.format(j=j, r=4 - j), f'neck/fusion_{j}/projection', 'conv')
    for u in (1, 2):
      for c in (1, 2):
        rules += _weight_bias(fusion_unit.format(j=j, r=4 - j, u=u, c=c),
                              f'neck/fusion_{j}/residual_{u}/conv{c}', 'conv')
  for name, flax in zip(head, ('conv1', 'conv2', 'conv3')):
    rules += _weight_bias(name, f'head/{flax}', 'conv')
  return rules


def _original_rules() -> list[_Rule]:
  b = 'pretrained.blocks.{i}'
  f = 'backbone/blocks_{i}'
  rules = [
      _Rule('pretrained.cls_token', 'backbone/cls_token'),
      _Rule('pretrained.mask_token', 'backbone/mask_token'),
      _Rule('pretrained.pos_embed', 'backbone/pos_embed'),
      *_weight_bias('pretrained.patch_embed.proj', 'backbone/patch_embed', 'conv'),
      *_norm(f'{b}.norm{{n}}', f'{f}/norm{{n}}'),
      _Rule(f'{b}.attn.qkv.weight', f'{f}/attn/{{qkv}}/kernel', 'qkv'),
      _Rule(f'{b}.attn.qkv.bias', f'{f}/attn/{{qkv}}/bias', 'qkv'),
      *_weight_bias(f'{b}.attn.proj', f'{f}/attn/proj', 'linear'),
      _Rule(f'{b}.ls{{n}}.gamma', f'{f}/ls{{n}}/gamma'),
      *_weight_bias(f'{b}.mlp.fc{{n}}', f'{f}/mlp/fc{{n}}', 'linear'),
      *_norm('pretrained.norm', 'backbone/norm'),
  ]
  s = 'depth_head.scratch'
  return rules + _neck_and_head(
      'depth_head.projects.{i}', 'depth_head.resize_layers.{i}', s + '.layer{m}_rn.weight',
      s + '.refinenet{r}.out_conv', s + '.refinenet{r}.resConfUnit{u}.conv{c}',
      (s + '.output_conv1', s + '.output_conv2.0', s + '.output_conv2.2'))


def _hf_rules(attention: str) -> list[_Rule]:
  b = 'backbone.encoder.layer.{i}'
  f = 'backbone/blocks_{i}'
  if attention == 'hub':
    qkv = [_Rule(f'{b}.attention.attention.{{qkv}}.weight', f'{f}/attn/{{qkv}}/kernel', 'linear'),
           _Rule(f'{b}.attention.attention.{{qkv}}.bias', f'{f}/attn/{{qkv}}/bias')]
    proj = f'{b}.attention.output.dense'
  else:  # transformers >= 5 module names
    qkv = [rule for short, name in zip('qkv', _QKV)
           for rule in _weight_bias(f'{b}.attention.{short}_proj', f'{f}/attn/{name}', 'linear')]
    proj = f'{b}.attention.o_proj'
  rules = [
      _Rule('backbone.embeddings.cls_token', 'backbone/cls_token'),
      _Rule('backbone.embeddings.mask_token', 'backbone/mask_token'),
      _Rule('backbone.embeddings.position_embeddings', 'backbone/pos_embed'),
      *_weight_bias('backbone.embeddings.patch_embeddings.projection', 'backbone/patch_embed',
                    'conv'),
      *_norm(f'{b}.norm{{n}}', f'{f}/norm{{n}}'),
      *qkv,
      *_weight_bias(proj, f'{f}/attn/proj', 'linear'),
      _Rule(f'{b}.layer_scale{{n}}.lambda1', f'{f}/ls{{n}}/gamma'),
      *_weight_bias(f'{b}.mlp.fc{{n}}', f'{f}/mlp/fc{{n}}', 'linear'),
      *_norm('backbone.layernorm', 'backbone/norm'),
  ]
  fs = 'neck.fusion_stage.layers.{j}'
  return rules + _neck_and_head(
      'neck.reassemble_stage.layers.{i}.projection', 'neck.reassemble_stage.layers.{i}.resize',
      'neck.convs.{i}.weight', fs + '.projection', fs + '.residual_layer{u}.convolution{c}',
      ('head.conv1', 'head.conv2', 'head.conv3'))


_RULES = {'original': _original_rules(), 'hf': _hf_rules('hub'), 'hf_v5': _hf_rules('v5')}
_UNUSED = {
    'original': re.compile(r'depth_head\.scratch\.refinenet4\.resConfUnit1\.'),
    'hf': re.compile(r'neck\.fusion_stage\.layers\.0\.residual_layer1\.'),
    'hf_v5': re.compile(r'neck\.fusion_stage\.layers\.0\.residual_layer1\.'),
}


def detect_naming(state_dict: Mapping[str, Any]) -> str:
  """'original', 'hf' (hub files) or 'hf_v5' (a transformers >= 5 ``state_dict()``)."""
  keys = list(state_dict)
  if any(k.startswith('pretrained.') for k in keys):
    return 'original'
  if any('.attention.q_proj.' in k for k in keys):
    return 'hf_v5'
  if any(k.startswith('backbone.embeddings.') for k in keys):
    return 'hf'
  raise CheckpointError('not a Depth Anything V2 checkpoint: no pretrained.* (original) or '
                        f'backbone.embeddings.* (HF) keys; first keys: {keys[:5]}')


def _convert(kind: str, array: np.ndarray) -> np.ndarray:
  if kind == 'linear':
    return common.linear(array)
  if kind == 'conv':
    return common.conv(array)
  if kind == 'conv_transpose':
    return common.conv_transpose(array)
  return np.asarray(array)


def _torch_name(flax_key: str, naming: str) -> str:
  for rule in _RULES[naming]:
    fields = rule.match_flax(flax_key)
    if fields is not None:
      return rule.torch.format(**fields)
  return flax_key


def checkpoint_key(flax_path: str, naming: str = 'hf') -> str:
  """The checkpoint key of a flat Flax path in ``naming`` (the path itself if none maps it)."""
  return _torch_name(flax_path, naming)


def unmatched_keys(state_dict: Mapping[str, Any], naming: str = 'hf') -> list[str]:
  """The keys of ``state_dict`` that no rule of ``naming`` maps and that are not known-unused."""
  return sorted(k for k in state_dict if not _UNUSED[naming].match(k)
                and all(rule.match_torch(k) is None for rule in _RULES[naming]))


def convert_depth_anything_state_dict(
    state_dict: Mapping[str, np.ndarray], source: str | Path = '<state dict>'
) -> tuple[dict[str, np.ndarray], dict[str, str]]:
  """Checkpoint arrays -> (flat ``{'backbone/...': array}``, ``{flax path: checkpoint key}``).

  Known-unused keys are dropped; any other unmapped key raises ``CheckpointError``.
  """
  naming = detect_naming(state_dict)
  converted, origin, unexpected = {}, {}, []
  for key, value in state_dict.items():
    if _UNUSED[naming].match(key):
      continue
    for rule in _RULES[naming]:
      fields = rule.match_torch(key)
      if fields is None:
        continue
      if rule.kind == 'qkv':
        rows = np.asarray(value).shape[0]
        if rows % 3:
          raise CheckpointError(f'{source}: {key} has {rows} rows, not q, k and v stacked')
        for name, part in zip(_QKV, np.split(np.asarray(value), 3, axis=0)):
          flax_key = rule.flax.format(**fields, qkv=name)
          converted[flax_key] = common.linear(part) if part.ndim == 2 else part
          origin[flax_key] = key
      else:
        flax_key = rule.flax.format(**fields)
        converted[flax_key] = _convert(rule.kind, value)
        origin[flax_key] = key
      break
    else:
      unexpected.append(key)
  if unexpected:
    raise CheckpointError(f'{source}: unexpected keys for Depth Anything V2 ({naming} naming) '
                          f'({len(unexpected)}): {", ".join(sorted(unexpected)[:12])}')
  return converted, origin


def detect_variant(converted: Mapping[str, np.ndarray], source: str | Path = '') -> str:
  """vits / vitb / vitl from the embedding width (the CLS token's last axis)."""
  if 'backbone/cls_token' not in converted:
    raise CheckpointError(f'{source}: the checkpoint has no CLS token (pretrained.cls_token / '
                          'backbone.embeddings.cls_token); cannot detect the variant')
  width = int(converted['backbone/cls_token'].shape[-1])
  for name, vit in VARIANTS.items():
    if vit.width == width:
      return name
  raise CheckpointError(f'{source}: embedding width {width} (cls_token) matches no variant '
                        f'{ {k: v.width for k, v in VARIANTS.items()} }; pass variant= and sizes')


def _check_against(template: Mapping[str, Any], converted: Mapping[str, np.ndarray],
                   origin: Mapping[str, str], naming: str, source: str | Path,
                   allow_missing: Iterable[str]) -> None:
  """Name every missing, unexpected and mis-shaped entry by its checkpoint key."""
  allow = set(allow_missing)
  missing = sorted(_torch_name(k, naming) for k in template if k not in converted
                   and k not in allow)
  unexpected = sorted(origin[k] for k in converted if k not in template)
  mismatched = sorted(
      f'{origin[k]} -> {k}: checkpoint {tuple(converted[k].shape)} vs model '
      f'{tuple(np.shape(template[k]))}'
      for k in converted if k in template and tuple(converted[k].shape) != tuple(
          np.shape(template[k])))
  problems = [f'{title} ({len(items)}): {", ".join(sorted(set(items))[:12])}'
              for title, items in (('missing keys', missing), ('unexpected keys', unexpected),
                                   ('shape mismatches', mismatched)) if items]
  if problems:
    raise CheckpointError(f'{source}: checkpoint does not match the model ({naming} naming); '
                          + '; '.join(problems))


def fill_depth_params(template: Mapping[str, Any], state_dict: Mapping[str, np.ndarray],
                      source: str | Path = '<state dict>',
                      allow_missing: Iterable[str] = ()) -> dict[str, Any]:
  """A ``DepthAnythingV2`` params tree shaped like ``template``, filled from ``state_dict``.

  ``allow_missing`` lists flat Flax paths (e.g. adapter leaves) that keep the template value.
  """
  converted, origin = convert_depth_anything_state_dict(state_dict, source)
  flat = traverse_util.flatten_dict(template, sep='/')
  _check_against(flat, converted, origin, detect_naming(state_dict), source, allow_missing)
  return common.fill_params(template, converted, source, allow_missing=allow_missing)


def load_depth_anything_v2(path: str | Path, head: str = 'relative', *,
                           variant: str | None = None,
                           pos_embed_interpolation: str | None = None,
                           dtype: jnp.dtype = jnp.float32,
                           **sizes: Any) -> tuple[DepthAnythingV2, dict]:
  """``(model, {'params': ...})`` from an HF ``.safetensors`` or an original ``.pth`` file.

  The variant comes from the checkpoint's shapes unless given. ``pos_embed_interpolation``
  defaults to the file's own family: 'hf' for HF files, 'original' for ``.pth`` (pass 'hf' to
  run an original checkpoint as Endo-FASt3r does). ``sizes`` are ``build_depth_anything``'s
  size overrides (width, depth, num_heads, features, out_channels, out_indices).
  """
  state_dict = common.read_state_dict(path)
  naming = detect_naming(state_dict)
  converted, _ = convert_depth_anything_state_dict(state_dict, path)
  variant = variant or detect_variant(converted, path)
  rule = pos_embed_interpolation or ('original' if naming == 'original' else 'hf')
  model = build_depth_anything(variant, head, rule, dtype=dtype, **sizes)
  shapes = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 14, 14, 3), jnp.float32))
  # Zero-stride views: shape and dtype for the checks, no memory for the template.
  template = jax.tree.map(lambda s: np.broadcast_to(np.zeros((), s.dtype), s.shape),
                          shapes['params'])
  params = fill_depth_params(template, state_dict, path)
  return model, {'params': jax.tree.map(jnp.asarray, params)}


def _to_torch_layout(kind: str, array: np.ndarray) -> np.ndarray:
  """The inverse of ``_convert``: a Flax leaf in the checkpoint's torch layout."""
  array = np.asarray(array)
  if kind == 'linear':
    return np.ascontiguousarray(array.T)
  if kind == 'conv':
    return np.ascontiguousarray(array.transpose(3, 2, 0, 1))
  if kind == 'conv_transpose':
    return np.ascontiguousarray(array.transpose(2, 3, 0, 1))
  return array


def depth_anything_state_dict(params: Mapping[str, Any]) -> dict[str, np.ndarray]:
  """``DepthAnythingV2`` params -> a state dict in the HF hub naming (the importer's inverse).

  Adapter leaves have no place in an official file and are refused; export a plain model.
  """
  state = {}
  for path, value in traverse_util.flatten_dict(dict(params), sep='/').items():
    for rule in _RULES['hf']:
      fields = rule.match_flax(path)
      if fields is not None:
        state[rule.torch.format(**fields)] = _to_torch_layout(rule.kind, value)
        break
    else:
      raise CheckpointError(f'{path}: no Depth Anything V2 checkpoint key for this parameter')
  return state
