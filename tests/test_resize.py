"""resize.py against torch.nn.functional.interpolate."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from endofast3r_jax import resize


def _torch(x_nhwc, **kw):
  t = torch.from_numpy(np.ascontiguousarray(x_nhwc.transpose(0, 3, 1, 2)))
  return F.interpolate(t, **kw).numpy().transpose(0, 2, 3, 1)


@pytest.mark.parametrize('mode', ['bilinear', 'bicubic'])
@pytest.mark.parametrize('align_corners', [False, True])
@pytest.mark.parametrize('in_hw,out_hw', [((18, 22), (256, 320)), ((37, 37), (18, 22)),
                                          ((256, 320), (410, 512)), ((64, 80), (32, 40))])
def test_size_matches_torch(rng, mode, align_corners, in_hw, out_hw):
  x = rng.standard_normal((2, *in_hw, 3)).astype(np.float32)
  got = np.asarray(resize.resize(x, out_hw, mode=mode, align_corners=align_corners))
  want = _torch(x, size=out_hw, mode=mode, align_corners=align_corners)
  np.testing.assert_allclose(got, want, atol=2e-5, rtol=1e-5)


@pytest.mark.parametrize('mode,align_corners', [('bilinear', True), ('bilinear', False),
                                                ('bicubic', False), ('nearest', False)])
@pytest.mark.parametrize('in_hw,out_hw', [((9, 11), (32, 40)), ((37, 37), (18, 22))])
def test_gradient_matches_torch(rng, mode, align_corners, in_hw, out_hw):
  # The gradient is a hand-written rule (gathers with the transposed matrix's taps).
  x = rng.standard_normal((2, *in_hw, 3)).astype(np.float32)
  weight = rng.standard_normal((2, *out_hw, 3)).astype(np.float32)
  kw = {} if mode == 'nearest' else {'align_corners': align_corners}
  got = jax.grad(lambda v: jnp.sum(resize.resize(v, out_hw, mode=mode, **kw) * weight))(x)
  t = torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2))).requires_grad_()
  out = F.interpolate(t, size=out_hw, mode=mode, **kw)
  (out * torch.from_numpy(np.ascontiguousarray(weight.transpose(0, 3, 1, 2)))).sum().backward()
  np.testing.assert_allclose(np.asarray(got), t.grad.numpy().transpose(0, 2, 3, 1),
                             atol=1e-4, rtol=1e-5)


def test_bicubic_scale_factor_rule_of_depth_anything(rng):
  # The original DA-V2 pos-embed rule: scale_factor=(n + 0.1) / 37, output floor(37 * f) = n.
  x = rng.standard_normal((1, 37, 37, 8)).astype(np.float32)
  factors = ((18 + 0.1) / 37, (22 + 0.1) / 37)
  got = np.asarray(resize.resize_bicubic(x, scale_factor=factors))
  want = _torch(x, scale_factor=factors, mode='bicubic', align_corners=False)
  assert got.shape == (1, 18, 22, 8)
  np.testing.assert_allclose(got, want, atol=2e-5, rtol=1e-5)


def test_nearest_matches_torch(rng):
  x = rng.standard_normal((1, 8, 10, 2)).astype(np.float32)
  got = np.asarray(resize.resize_nearest(x, (16, 20)))
  np.testing.assert_array_equal(got, _torch(x, size=(16, 20), mode='nearest'))


def test_rejects_non_nhwc():
  with pytest.raises(ValueError, match='NHWC'):
    resize.resize_bilinear(np.zeros((4, 4, 3), np.float32), (8, 8), align_corners=True)
