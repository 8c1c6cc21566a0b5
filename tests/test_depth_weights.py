"""Depth Anything V2 checkpoint import: namings, variant detection, error reporting, safety."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import save_file

from endofast3r_jax.weights import depth_anything as da
from endofast3r_jax.weights.common import read_state_dict
from endofast3r_jax.weights.errors import CheckpointError, UnsafeCheckpointError

# A tiny HF model: 4 blocks of width 64, every block tapped, 8-channel neck.
TINY = dict(variant='vits', width=64, depth=4, num_heads=2, features=16,
            out_channels=(8, 8, 16, 16), out_indices=(0, 1, 2, 3))


@pytest.fixture(scope='module')
def torch():
  return pytest.importorskip('torch')


@pytest.fixture(scope='module')
def tiny_hf(tmp_path_factory, torch):
  transformers = pytest.importorskip('transformers')
  torch.manual_seed(1)
  backbone = transformers.Dinov2Config(
      hidden_size=64, num_hidden_layers=4, num_attention_heads=2, patch_size=14, image_size=518,
      out_indices=[1, 2, 3, 4], apply_layernorm=True, reshape_hidden_states=False)
  config = transformers.DepthAnythingConfig(
      backbone_config=backbone, reassemble_hidden_size=64, neck_hidden_sizes=[8, 8, 16, 16],
      fusion_hidden_size=16,
      head_hidden_size=32, reassemble_factors=[4, 2, 1, 0.5], depth_estimation_type='relative',
      max_depth=1)
  model = transformers.DepthAnythingForDepthEstimation(config).eval()
  with torch.no_grad():
    for p in model.parameters():
      p.add_(0.05 * torch.randn_like(p))
    model.head.conv3.bias.fill_(0.5)
  path = tmp_path_factory.mktemp('tiny') / 'hub'
  model.save_pretrained(path)
  return model, path / 'model.safetensors'


def test_tiny_hub_file_matches_hf(tiny_hf, rng, torch):
  model, path = tiny_hf
  x = rng.standard_normal((2, 42, 56, 3)).astype(np.float32)
  with torch.no_grad():
    ref = model(pixel_values=torch.from_numpy(x).permute(0, 3, 1, 2)).predicted_depth.numpy()
  net, variables = da.load_depth_anything_v2(path, **TINY)
  out = np.asarray(jax.jit(net.apply)(variables, jnp.asarray(x)))
  np.testing.assert_array_less(np.abs(out - ref).max(), 1e-4 * np.abs(ref).max())


def test_transformers5_state_dict_naming_loads_the_same(tiny_hf, tmp_path):
  model, hub_path = tiny_hf
  state = {k: v.numpy() for k, v in model.state_dict().items()}
  assert any('.attention.q_proj.' in k for k in state)  # transformers >= 5 module names
  path = tmp_path / 'v5.safetensors'
  save_file(state, str(path))
  _, hub = da.load_depth_anything_v2(hub_path, **TINY)
  _, v5 = da.load_depth_anything_v2(path, **TINY)
  jax.tree.map(np.testing.assert_array_equal, hub, v5)


def test_known_unused_keys_are_dropped(tiny_hf):
  _, path = tiny_hf
  state = read_state_dict(path)
  assert any(k.startswith('neck.fusion_stage.layers.0.residual_layer1.') for k in state)
  converted, origin = da.convert_depth_anything_state_dict(state)
  assert not any(k.startswith('neck/fusion_0/residual_1/') for k in converted)
  assert origin['backbone/blocks_2/attn/value/kernel'] == (
      'backbone.encoder.layer.2.attention.attention.value.weight')


def _write(tmp_path, state):
  path = tmp_path / 'edited.safetensors'
  save_file(state, str(path))
  return path


def test_missing_key_is_named(tiny_hf, tmp_path):
  state = read_state_dict(tiny_hf[1])
  del state['head.conv1.weight']
  with pytest.raises(CheckpointError, match=r'missing keys \(1\): head\.conv1\.weight'):
    da.load_depth_anything_v2(_write(tmp_path, state), **TINY)


def test_wrong_shape_is_named(tiny_hf, tmp_path):
  state = read_state_dict(tiny_hf[1])
  state['backbone.encoder.layer.1.mlp.fc1.bias'] = np.zeros(7, np.float32)
  with pytest.raises(CheckpointError, match=r'backbone\.encoder\.layer\.1\.mlp\.fc1\.bias'):
    da.load_depth_anything_v2(_write(tmp_path, state), **TINY)


def test_unexpected_key_is_named(tiny_hf, tmp_path):
  state = read_state_dict(tiny_hf[1])
  state['neck.extra_conv.weight'] = np.zeros((1,), np.float32)
  with pytest.raises(CheckpointError, match=r'neck\.extra_conv\.weight'):
    da.load_depth_anything_v2(_write(tmp_path, state), **TINY)


def test_extra_block_is_unexpected(tiny_hf, tmp_path):
  state = read_state_dict(tiny_hf[1])
  state['backbone.encoder.layer.9.norm1.weight'] = np.zeros((64,), np.float32)
  with pytest.raises(CheckpointError, match=r'unexpected keys.*layer\.9\.norm1\.weight'):
    da.load_depth_anything_v2(_write(tmp_path, state), **TINY)


@pytest.mark.parametrize('width, variant', [(384, 'vits'), (768, 'vitb'), (1024, 'vitl')])
def test_variant_from_width(width, variant):
  converted = {'backbone/cls_token': np.zeros((1, 1, width), np.float32)}
  assert da.detect_variant(converted) == variant


def test_unknown_width_is_an_error():
  with pytest.raises(CheckpointError, match='width 100'):
    da.detect_variant({'backbone/cls_token': np.zeros((1, 1, 100), np.float32)})


def test_not_a_depth_checkpoint(tmp_path):
  with pytest.raises(CheckpointError, match='not a Depth Anything V2 checkpoint'):
    da.load_depth_anything_v2(_write(tmp_path, {'enc_blocks.0.norm1.weight': np.zeros(3)}))


class _Hostile:
  def __init__(self, sentinel):
    self.sentinel = sentinel

  def __reduce__(self):
    return os.system, (f'touch {self.sentinel}',)


def test_hostile_pth_runs_nothing(tmp_path, torch):
  sentinel = tmp_path / 'pwned'
  path = tmp_path / 'depth_anything_v2_vits.pth'
  torch.save({'pretrained.cls_token': torch.zeros(1, 1, 384), 'x': _Hostile(sentinel)}, path)
  with pytest.raises(UnsafeCheckpointError, match='os.system|posix.system'):
    da.load_depth_anything_v2(path)
  assert not sentinel.exists()
