"""Reloc3r in Flax vs mini-dust3r's CroCo blocks wired as Reloc3r, from one random state dict.

Real ViT-L / ViT-B widths. The default suite runs 2 encoder + 2 decoder blocks on a 64×80 pair
(4×5 patches); the slow test runs the real 24 / 12 blocks on 384×512 (24×32 patches).
"""

import jax
import numpy as np
import pytest
import torch

from endofast3r_jax.models.reloc3r import Reloc3r
from endofast3r_jax.weights.reloc3r import reloc3r_variables_from_state_dict
from tests.pose_torch_reference import TorchReloc3r, randomize_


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
