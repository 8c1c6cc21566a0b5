"""Reloc3r checkpoint import: key map (all 606 keys), file formats, renames and error messages."""

import jax
import numpy as np
import pytest
import torch
from flax import traverse_util
from safetensors.numpy import save_file

from endofast3r_jax.models.reloc3r import Reloc3r
from endofast3r_jax.pretrained import reloc3r
from endofast3r_jax.weights.errors import CheckpointError
from endofast3r_jax.weights.reloc3r import flax_name
from tests.pose_torch_reference import TorchReloc3r, randomize_

TINY = dict(enc_width=64, enc_depth=2, enc_heads=4, dec_width=32, dec_depth=2, dec_heads=2,
            head_width=32)


def _flax_shape(shape: tuple[int, ...]) -> tuple[int, ...]:
  if len(shape) == 4:  # OIHW → HWIO
    return (shape[2], shape[3], shape[1], shape[0])
  return tuple(reversed(shape))


def test_all_606_keys_map_onto_the_flax_tree():
  """Real size: every torch key/shape lands on exactly one Flax leaf; 426,523,916 params."""
  with torch.device('meta'):
    sd = TorchReloc3r('reloc3r').state_dict()
  assert len(sd) == 606
  mapped = {flax_name(k, v.ndim): _flax_shape(tuple(v.shape)) for k, v in sd.items()}
  x = jax.ShapeDtypeStruct((1, 16, 16, 3), np.float32)
  shapes = jax.eval_shape(Reloc3r(head='reloc3r').init, jax.random.PRNGKey(0), x, x)['params']
  flat = {k: v.shape for k, v in traverse_util.flatten_dict(shapes, sep='/').items()}
  assert mapped == flat
  assert sum(int(np.prod(s)) for s in flat.values()) == 426_523_916


@pytest.fixture(scope='module')
def tiny():
  model = TorchReloc3r('reloc3r', **TINY).eval()
  sd = randomize_(model, seed=3)
  views = np.random.default_rng(1).uniform(-1, 1, (2, 2, 3, 32, 48)).astype(np.float32)
  with torch.no_grad():
    ref = [t.numpy() for t in model(*map(torch.from_numpy, views))]
  return sd, views.transpose(0, 1, 3, 4, 2), ref


_APPLY = {head: jax.jit(Reloc3r(head=head, **TINY).apply) for head in ('reloc3r', 'reloc3rx')}


def _check_outputs(model, variables, views, ref, with_pose=True):
  assert model == Reloc3r(head=model.head, **TINY)
  out = _APPLY[model.head](variables, *views)
  for ours, expected in zip(out['tokens'], ref[:2]):
    np.testing.assert_allclose(np.asarray(ours), expected, atol=2e-5)
  if with_pose:
    np.testing.assert_allclose(np.asarray(out['pose']), ref[2], atol=2e-5)
  return out


def _save_pth(path, obj):
  torch.save({k: torch.from_numpy(v) for k, v in obj.items()} if 'model' not in obj
             else {'model': {k: torch.from_numpy(v) for k, v in obj['model'].items()}}, path)
  return path


@pytest.mark.parametrize('layout', ['nested', 'plain', 'safetensors'])
def test_load_file_formats(layout, tiny, tmp_path):
  sd, views, ref = tiny
  if layout == 'nested':
    path = _save_pth(tmp_path / 'Reloc3r-512.pth', {'model': sd})
  elif layout == 'plain':
    path = _save_pth(tmp_path / 'Reloc3r-224.pth', sd)
  else:
    path = tmp_path / 'model.safetensors'
    save_file(sd, str(path))
  model, variables = reloc3r(path, head='reloc3r', **TINY)
  _check_outputs(model, variables, views, ref)


def test_dust3r_style_renames(tiny, tmp_path):
  """dec_blocks2.* replaces dec_blocks.*; head4.* is the pose head (Endo-FASt3r's loader)."""
  sd, views, ref = tiny
  renamed = {}
  for k, v in sd.items():
    if k.startswith('dec_blocks.'):
      renamed[k.replace('dec_blocks', 'dec_blocks2', 1)] = v
      renamed[k] = np.zeros_like(v)  # overwritten by dec_blocks2, as in the reference
    elif k.startswith('pose_head.'):
      renamed[k.replace('pose_head', 'head4', 1)] = v
    else:
      renamed[k] = v
  model, variables = reloc3r(_save_pth(tmp_path / 'dust3r.pth', {'model': renamed}), **TINY)
  _check_outputs(model, variables, views, ref)


def test_reloc3rx_keeps_fresh_head(tiny, tmp_path):
  sd, views, ref = tiny
  path = _save_pth(tmp_path / 'Reloc3r-512.pth', {'model': sd})
  model, variables = reloc3r(path, head='reloc3rx', **TINY)
  head = variables['params']['head']
  assert head['fc_rot']['kernel'].shape == (32, 3)
  assert not np.allclose(head['proj']['kernel'], sd['pose_head.proj.weight'].T)
  out = _check_outputs(model, variables, views, ref, with_pose=False)
  # A fresh reloc3rx head scales its outputs by 0.001: near-identity rotations.
  np.testing.assert_allclose(np.asarray(out['pose'])[:, :3, :3],
                             np.broadcast_to(np.eye(3), (2, 3, 3)), atol=0.05)


def test_errors_name_the_keys(tiny, tmp_path):
  sd, _, _ = tiny
  broken = {k: v for k, v in sd.items() if k != 'enc_norm.weight'}
  broken['mask_token'] = np.zeros((1, 1, 32), np.float32)
  broken['decoder_embed.bias'] = np.zeros((7,), np.float32)
  path = _save_pth(tmp_path / 'broken.pth', broken)
  with pytest.raises(CheckpointError) as info:
    reloc3r(path, **TINY)
  message = str(info.value)
  for name in ('broken.pth', 'enc_norm/scale', 'mask_token', 'decoder_embed/bias: checkpoint (7,)'):
    assert name in message


def test_non_strict_drops_unexpected_keys(tiny, tmp_path):
  sd, views, ref = tiny
  extra = dict(sd, mask_token=np.zeros((1, 1, 32), np.float32))
  path = _save_pth(tmp_path / 'extra.pth', extra)
  model, variables = reloc3r(path, strict=False, **TINY)
  _check_outputs(model, variables, views, ref)


def test_two_heads_are_refused(tiny, tmp_path):
  sd, _, _ = tiny
  both = dict(sd, **{k.replace('pose_head', 'head4', 1): v for k, v in sd.items()
                     if k.startswith('pose_head.')})
  with pytest.raises(CheckpointError, match='two pose heads'):
    reloc3r(_save_pth(tmp_path / 'both.pth', both), **TINY)
