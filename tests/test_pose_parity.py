"""Reloc3r in Flax vs mini-dust3r's CroCo blocks wired as Reloc3r, from one random state dict.

Real ViT-L / ViT-B widths. The default suite runs 2 encoder + 2 decoder blocks on a 64×80 pair
(4×5 patches); the slow test runs the real 24 / 12 blocks on 384×512 (24×32 patches). With
DoMoRA on every fused qkv (random non-zero DoRA and MoRA weights, the reference's wrapper
written in tests/pose_torch_reference.py), the values, the adapter gradients and the merged
(``--merge_adapters``) model are compared too.
"""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from configs import scared
from endofast3r_jax import adapters as A
from endofast3r_jax.evaluation import predictors
from endofast3r_jax.models.reloc3r import Reloc3r
from endofast3r_jax.weights.common import fill_params
from endofast3r_jax.weights.reloc3r import (convert_reloc3r_state_dict,
                                            reloc3r_variables_from_state_dict)
from tests.pose_torch_reference import TorchReloc3r, add_domora_, randomize_, train_adapters_


def _compare(enc_depth: int, dec_depth: int, size: tuple[int, int], batch: int, rng) -> None:
  torch_model = TorchReloc3r('reloc3r', enc_depth=enc_depth, dec_depth=dec_depth).eval()
  sd = randomize_(torch_model, seed=0)
  views = rng.uniform(-1, 1, (2, batch, 3) + size).astype(np.float32)
  with torch.no_grad():
    ref1, ref2, ref_pose = (t.numpy() for t in torch_model(*map(torch.from_numpy, views)))
  del torch_model

  model = Reloc3r(head='reloc3r', enc_depth=enc_depth, dec_depth=dec_depth)
  variables = reloc3r_variables_from_state_dict(model, sd)
  del sd
  out = jax.jit(model.apply)(variables, *(v.transpose(0, 2, 3, 1) for v in views))
  dec1, dec2 = (np.asarray(t) for t in out['tokens'])
  for ours, ref in ((dec1, ref1), (dec2, ref2)):
    assert ours.shape == ref.shape
    err = np.max(np.abs(ours - ref))
    assert err <= 1e-4 * np.max(np.abs(ref)), f'decoder tokens: max|Δ| {err:.3g}'
  np.testing.assert_allclose(np.asarray(out['pose']), ref_pose, atol=1e-4)


def test_encoder_decoder_head_parity_small_grid(rng):
  _compare(enc_depth=2, dec_depth=2, size=(64, 80), batch=1, rng=rng)


@pytest.mark.slow
def test_full_reloc3r_parity_384x512(rng):
  _compare(enc_depth=24, dec_depth=12, size=(384, 512), batch=1, rng=rng)


# ---------------------------------------------------------------- DoMoRA on every qkv
ENC_RANKS, DEC_RANKS = (20, 18), (14, 12)  # pads 16, 2 | 2, 0; the fused qkv tiles 3 times
_QKV = re.compile(r'(?:enc|dec)_blocks\.\d+\.attn\.qkv')


def _domora_reference(seed: int = 0) -> TorchReloc3r:
  """Reloc3rX with the reference's DoMoRA on both qkv and trained-like (non-zero) adapters."""
  model = TorchReloc3r('reloc3rx', enc_depth=len(ENC_RANKS), dec_depth=len(DEC_RANKS)).eval()
  randomize_(model, seed)
  with torch.no_grad():  # rotations and translations of ~0.1 after the head's 0.001
    for layer in (model.pose_head.fc_t, model.pose_head.fc_rot):
      layer.weight.mul_(100.0)
      layer.bias.mul_(100.0)
  add_domora_(model, ENC_RANKS, DEC_RANKS)
  train_adapters_(model, seed + 1)
  return model


def _domora_variables(model: Reloc3r, sd: dict[str, np.ndarray]) -> dict:
  """Every leaf from the torch state dict: Reloc3r's key map plus the adapter conversion."""
  flat = convert_reloc3r_state_dict({k: v for k, v in sd.items() if not _QKV.match(k)})
  for prefix in sorted({_QKV.match(k).group(0) for k in sd if _QKV.match(k)}):
    flat.update(A.convert_adapter_state(sd, prefix,
                                        prefix.replace('.', '_', 1).replace('.', '/')))
  x = jax.ShapeDtypeStruct((1, 16, 16, 3), jnp.float32)
  shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0), x, x)['params']
  template = jax.tree.map(lambda s: np.broadcast_to(np.zeros((), s.dtype), s.shape), shapes)
  return {'params': jax.tree.map(jnp.asarray, fill_params(template, flat, 'torch DoMoRA'))}


def _relative(ours, ref) -> float:
  return float(np.max(np.abs(np.asarray(ours) - ref)) / np.max(np.abs(ref)))


def test_domora_adapters_match_torch_values_gradients_and_merge(rng):
  """Real widths (1024 / 768), DoMoRA with random non-zero DoRA and MoRA weights on the fused
  qkv of 2 encoder and 2 decoder blocks: tokens, pose and the adapter gradients vs torch; the
  merged tree (predict's --merge_adapters) on the plain model gives the same outputs."""
  torch_model = _domora_reference()
  sd = {k: v.detach().numpy().copy() for k, v in torch_model.state_dict().items()}
  views = rng.uniform(-1, 1, (2, 1, 3, 64, 80)).astype(np.float32)
  cotangent = rng.standard_normal((1, 20, 768)).astype(np.float32)
  for name, p in torch_model.named_parameters():
    p.requires_grad_('attn.qkv.' in name and 'weight_v' not in name)
  ref1, ref2, ref_pose = torch_model(*map(torch.from_numpy, views))
  (ref2 * torch.from_numpy(cotangent)).sum().backward()
  torch_grads = {n: p.grad.numpy() for n, p in torch_model.named_parameters() if p.requires_grad}
  ref1, ref2, ref_pose = (t.detach().numpy() for t in (ref1, ref2, ref_pose))

  spec = lambda r: A.AdapterSpec('domora', r, r)
  model = Reloc3r(head='reloc3rx', enc_depth=2, dec_depth=2,
                  enc_adapters=tuple(map(spec, ENC_RANKS)),
                  dec_adapters=tuple(map(spec, DEC_RANKS)))
  variables = _domora_variables(model, sd)
  nhwc = [jnp.asarray(v.transpose(0, 2, 3, 1)) for v in views]
  apply = lambda m, v: jax.jit(m.apply)(v, *nhwc)
  out = apply(model, variables)
  eye = np.eye(4, dtype=np.float32)
  for what, ours, ref in (('view-1 tokens', out['tokens'][0], ref1),
                          ('view-2 tokens', out['tokens'][1], ref2),
                          ('pose - I', np.asarray(out['pose']) - eye, ref_pose - eye)):
    err = _relative(ours, ref)
    assert err <= 1e-4, f'{what}: max|Δ|/max|ref| {err:.3g}'
  assert np.abs(ref_pose[:, :3, 3]).max() > 0.01  # a pose far from the identity
  identity = jax.tree_util.tree_map_with_path(
      lambda p, v: jnp.zeros_like(v) if 'adapter' in jax.tree_util.keystr(p) else v, variables)
  assert _relative(apply(model, identity)['tokens'][1], ref2) > 1e-2  # the adapters matter

  # d(<dec2, cotangent>)/d(adapter leaves) vs torch's gradients of the reference's trainables.
  def dec2_dot(params):
    return jnp.sum(model.apply({'params': params}, *nhwc)['tokens'][1] * cotangent)

  grads = jax.jit(jax.grad(dec2_dot))(variables['params'])
  for prefix in ('enc_blocks.0', 'enc_blocks.1', 'dec_blocks.0', 'dec_blocks.1'):
    ours = grads[prefix.replace('.', '_')]['attn']['qkv']['adapter']
    base = f'{prefix}.attn.qkv.base_layer'
    for leaf, ref in (('magnitude_delta', torch_grads[f'{base}.weight_m'][:, 0]),
                      ('bias_delta', torch_grads[f'{base}.bias']),
                      ('lora_a', torch_grads[f'{base}.lora_A'].T),
                      ('lora_b', torch_grads[f'{base}.lora_B'].T),
                      ('mora_m', torch_grads[f'{prefix}.attn.qkv.lora_A.weight'].T)):
      err = _relative(ours[leaf], ref)
      assert err <= 1e-4, f'{prefix} {leaf} gradient: max|Δ|/max|ref| {err:.3g}'

  config = scared.get_config()
  merged = predictors.merge_variables({'params': {'depth': {}, 'pose': variables['params']}},
                                      config)
  plain = Reloc3r(head='reloc3rx', enc_depth=2, dec_depth=2)
  merged_out = apply(plain, {'params': merged['params']['pose']})
  for what, ours, ref in (('merged view-2 tokens', merged_out['tokens'][1], ref2),
                          ('merged pose - I', np.asarray(merged_out['pose']) - eye, ref_pose - eye)):
    err = _relative(ours, ref)
    assert err <= 1e-4, f'{what}: max|Δ|/max|ref| {err:.3g}'
