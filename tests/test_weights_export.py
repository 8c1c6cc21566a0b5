"""Exporters to the official checkpoint namings: the importers read back every leaf exactly."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util
from safetensors.numpy import save_file

from endofast3r_jax.models.depth_anything import build_depth_anything
from endofast3r_jax.models.reloc3r import Reloc3r
from endofast3r_jax.weights import depth_anything as da_weights
from endofast3r_jax.weights import reloc3r as reloc3r_weights
from endofast3r_jax.weights.errors import CheckpointError

SMALL_DEPTH = dict(width=48, depth=4, num_heads=2, features=16, out_channels=(8, 16, 32, 32),
                   out_indices=(0, 1, 2, 3))
SMALL_POSE = dict(enc_width=48, enc_depth=2, enc_heads=2, dec_width=32, dec_depth=2, dec_heads=2,
                  head='reloc3r', head_width=32)


def _random_like(params, seed):
  """Standard-normal leaves of the shapes of ``params`` (arrays or ``jax.eval_shape``'s)."""
  flat = traverse_util.flatten_dict(params, sep='/')
  rng = np.random.default_rng(seed)
  return {k: rng.standard_normal(np.shape(v)).astype(np.float32) for k, v in flat.items()}


def test_depth_anything_hf_export_reads_back_exactly(tmp_path):
  model = build_depth_anything('vits', 'relative', **SMALL_DEPTH)
  flat = _random_like(jax.eval_shape(model.init, jax.random.key(0),
                                     jnp.zeros((1, 28, 28, 3)))['params'], 1)
  state = da_weights.depth_anything_state_dict(traverse_util.unflatten_dict(flat, sep='/'))
  assert da_weights.detect_naming(state) == 'hf'
  assert 'backbone.encoder.layer.3.attention.attention.query.weight' in state
  # torch layout: Linear (out, in), Conv (O, I, kH, kW)
  q = flat['backbone/blocks_3/attn/query/kernel']
  np.testing.assert_array_equal(state['backbone.encoder.layer.3.attention.attention.query.weight'],
                                q.T)
  head = flat['head/conv1/kernel']
  np.testing.assert_array_equal(state['head.conv1.weight'], head.transpose(3, 2, 0, 1))
  path = tmp_path / 'model.safetensors'
  save_file(state, str(path))
  _, variables = da_weights.load_depth_anything_v2(path, head='relative', variant='vits',
                                                              **SMALL_DEPTH)
  loaded = traverse_util.flatten_dict(variables['params'], sep='/')
  assert set(loaded) == set(flat)
  for key, value in flat.items():
    np.testing.assert_array_equal(np.asarray(loaded[key]), value, err_msg=key)


def test_reloc3r_export_reads_back_exactly(tmp_path):
  model = Reloc3r(**SMALL_POSE)
  x = jnp.zeros((1, 32, 32, 3))
  flat = _random_like(jax.eval_shape(model.init, jax.random.key(0), x, x)['params'], 2)
  state = reloc3r_weights.reloc3r_state_dict(traverse_util.unflatten_dict(flat, sep='/'))
  for key in ('enc_blocks.1.attn.qkv.weight', 'dec_blocks.0.cross_attn.projq.weight',
              'pose_head.res_conv.0.res_conv1.weight', 'pose_head.more_mlps.2.bias',
              'patch_embed.proj.weight', 'enc_norm.weight', 'dec_norm.bias'):
    assert key in state, key
  np.testing.assert_array_equal(state['enc_blocks.1.attn.qkv.weight'],
                                flat['enc_blocks_1/attn/qkv/kernel'].T)
  path = tmp_path / 'reloc3r.safetensors'
  save_file(state, str(path))
  _, variables = reloc3r_weights.load_reloc3r(path, head='reloc3r',
                                              **{k: v for k, v in SMALL_POSE.items()
                                                 if k != 'head'})
  loaded = traverse_util.flatten_dict(variables['params'], sep='/')
  assert set(loaded) == set(flat)
  for key, value in flat.items():
    np.testing.assert_array_equal(np.asarray(loaded[key]), value, err_msg=key)


def test_exporters_refuse_adapter_leaves():
  params = {'enc_blocks_0': {'attn': {'qkv': {'adapter': {'lora_a': np.zeros((2, 2))}}}}}
  with pytest.raises(CheckpointError, match='adapter'):
    reloc3r_weights.reloc3r_state_dict(params)
  with pytest.raises(CheckpointError, match='adapter'):
    da_weights.depth_anything_state_dict(
        {'backbone': {'blocks_0': {'attn': {'query': {'adapter': {'a': np.zeros(2)}}}}}})
