"""Import AF-SfMLearner's released ``.pth`` files into ``models/flow.FlowNet`` variables.

AF-SfMLearner (and Endo-FASt3r, which initialises from it) saves one state dict per network:
``position_encoder.pth`` + ``position.pth`` (optical flow) and ``transform_encoder.pth`` +
``transform.pth`` (appearance flow). Encoder keys are torchvision ResNet keys under ``encoder.``
(``encoder.fc.*`` is unused and ignored); decoder keys are the ``nn.ModuleList`` indices of the
decoder's ``OrderedDict``: ``decoder.{2·(4−i)+j}.conv.conv.*`` for ConvBlock (i, j) and
``decoder.{10+s}.*`` for the head of scale s (``.conv.`` inside for the reflection-padded
appearance head). A plain ImageNet ResNet-18 state dict (``conv1.weight`` with 3 input channels)
also loads into a two-image encoder: conv1 is repeated along the input channels and divided by
the number of images, as ``resnet_multiimage_input`` does.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from endofast3r_jax.models.flow import FlowNet
from endofast3r_jax.weights import common
from endofast3r_jax.weights.errors import CheckpointError

_BN = {'weight': 'scale', 'bias': 'bias', 'running_mean': 'mean', 'running_var': 'var'}
_IGNORED = re.compile(r'(.*\.)?num_batches_tracked$|^fc\.')
KINDS = {'optical_flow': 'position', 'appearance_flow': 'transform'}


def _module_path(torch_path: str) -> str:
  """``layer2.0.downsample.1`` -> ``layer2_0/downsample_bn`` (and the like)."""
  match = re.fullmatch(r'layer(\d)\.(\d+)\.(.+)', torch_path)
  if not match:
    return torch_path
  inner = {'downsample.0': 'downsample_conv', 'downsample.1': 'downsample_bn'}.get(
      match.group(3), match.group(3))
  return f'layer{match.group(1)}_{match.group(2)}/{inner}'


def convert_encoder_state_dict(state: Mapping[str, np.ndarray], num_input_images: int = 2,
                               source: str = 'encoder') -> tuple[dict, dict]:
  """torch ResnetEncoder state dict -> (flat params, flat batch_stats), paths relative to the
  encoder module (``conv1/kernel``, ``bn1/mean``, ``layer1_0/conv1/kernel``, ...)."""
  params, stats = {}, {}
  for key, value in state.items():
    key = key[len('encoder.'):] if key.startswith('encoder.') else key
    if _IGNORED.fullmatch(key):
      continue
    module, _, leaf = key.rpartition('.')
    path = _module_path(module)
    is_bn = path.split('/')[-1].startswith('bn') or path.endswith('downsample_bn')
    if is_bn and leaf in _BN:
      target = stats if leaf.startswith('running_') else params
      target[f'{path}/{_BN[leaf]}'] = np.asarray(value, np.float32)
    elif leaf == 'weight' and value.ndim == 4:
      if path == 'conv1' and num_input_images > 1 and value.shape[1] == 3:
        value = np.concatenate([value] * num_input_images, axis=1) / num_input_images
      params[f'{path}/kernel'] = common.conv(np.asarray(value, np.float32))
    else:
      raise CheckpointError(f'{source}: unexpected ResNet key {key!r} with shape {value.shape}')
  return params, stats


def _decoder_module(index: int) -> str:
  if index < 10:
    i, j = 4 - index // 2, index % 2
    return f'upconv_{i}_{j}'
  return f'head_{index - 10}'


def convert_decoder_state_dict(state: Mapping[str, np.ndarray], kind: str,
                               source: str = 'decoder') -> dict:
  """torch PositionDecoder / TransformDecoder state dict -> flat decoder params."""
  if kind not in KINDS:
    raise ValueError(f'kind must be one of {sorted(KINDS)}, got {kind!r}')
  params = {}
  for key, value in state.items():
    match = re.fullmatch(r'decoder\.(\d+)\.((?:conv\.)*)(weight|bias)', key)
    if not match:
      raise CheckpointError(f'{source}: unexpected {KINDS[kind]} decoder key {key!r}')
    index, leaf = int(match.group(1)), match.group(3)
    name = _decoder_module(index)
    if leaf == 'weight':
      params[f'{name}/conv/kernel'] = common.conv(np.asarray(value, np.float32))
    else:
      params[f'{name}/conv/bias'] = np.asarray(value, np.float32)
  return params


def convert_flow_net(encoder_state: Mapping[str, np.ndarray], decoder_state: Mapping[str, np.ndarray],
                     kind: str, num_input_images: int = 2) -> tuple[dict, dict]:
  """Both state dicts -> flat ('encoder/...', 'decoder/...') params and batch_stats."""
  enc_params, enc_stats = convert_encoder_state_dict(encoder_state, num_input_images)
  dec_params = convert_decoder_state_dict(decoder_state, kind)
  params = {f'encoder/{k}': v for k, v in enc_params.items()}
  params.update({f'decoder/{k}': v for k, v in dec_params.items()})
  return params, {f'encoder/{k}': v for k, v in enc_stats.items()}


def fill_flow_net(template: Mapping[str, Any], encoder_path: str | Path, decoder_path: str | Path,
                  kind: str) -> dict[str, Any]:
  """FlowNet variables ``{'params', 'batch_stats'}`` shaped like ``template``, from the files."""
  encoder_state = common.read_state_dict(encoder_path)
  decoder_state = common.read_state_dict(decoder_path)
  try:
    params, stats = convert_flow_net(encoder_state, decoder_state, kind)
  except CheckpointError as e:
    raise CheckpointError(f'{encoder_path} / {decoder_path}: {e}') from e
  source = f'{encoder_path} + {decoder_path}'
  return {'params': common.fill_params(template['params'], params, source),
          'batch_stats': common.fill_params(template['batch_stats'], stats, source)}


def load_flow_net(encoder_path: str | Path, decoder_path: str | Path, kind: str,
                  height: int = 256, width: int = 320) -> tuple[FlowNet, dict]:
  """A ResNet-18 FlowNet and its variables from AF-SfMLearner's two files for ``kind``
  ('optical_flow' = position_encoder + position, 'appearance_flow' = transform_encoder +
  transform)."""
  model = FlowNet(kind)
  dummy = np.zeros((1, height, width, 3), np.float32)
  template = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), dummy, dummy))
  template = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), template)
  return model, fill_flow_net(template, encoder_path, decoder_path, kind)
