"""Parity with the original Depth-Anything-V2 repository (the verbatim ``jkp-depth-anything-v2``).

The package imports ``torchvision.transforms.Compose`` at import time only for its pre-processing
pipeline, and PyPI's torchvision breaks beside the local torch wheel; a minimal stand-in is put in
``sys.modules`` for the import and removed afterwards.
"""

import importlib
import importlib.util
import sys
import types

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip('torch')
if importlib.util.find_spec('depth_anything_v2') is None:
  pytest.skip('jkp-depth-anything-v2 is not installed', allow_module_level=True)

from endofast3r_jax.models import depth_anything, dinov2  # noqa: E402
from endofast3r_jax.pretrained import depth_anything_v2  # noqa: E402

TOL = 1e-4


class _Compose:
  def __init__(self, transforms):
    self.transforms = transforms

  def __call__(self, sample):
    for transform in self.transforms:
      sample = transform(sample)
    return sample


def _import_original():
  """``depth_anything_v2.dpt`` with a stand-in torchvision when the real one is absent."""
  if importlib.util.find_spec('torchvision') is not None:
    return importlib.import_module('depth_anything_v2.dpt')
  stub = types.ModuleType('torchvision')
  stub.transforms = types.ModuleType('torchvision.transforms')
  stub.transforms.Compose = _Compose
  sys.modules.update({'torchvision': stub, 'torchvision.transforms': stub.transforms})
  try:
    return importlib.import_module('depth_anything_v2.dpt')
  finally:
    del sys.modules['torchvision'], sys.modules['torchvision.transforms']


@pytest.fixture(scope='module')
def original(tmp_path_factory):
  dpt = _import_original()
  torch.manual_seed(0)
  model = dpt.DepthAnythingV2('vits', features=64, out_channels=[48, 96, 192, 384]).eval()
  with torch.no_grad():
    for p in model.parameters():
      p.add_(0.02 * torch.randn_like(p))
    model.depth_head.scratch.output_conv2[2].weight.mul_(300.0)
    model.depth_head.scratch.output_conv2[2].bias.fill_(0.3)
  path = tmp_path_factory.mktemp('original') / 'depth_anything_v2_vits.pth'
  torch.save(model.state_dict(), path)
  return dpt, model, path


def test_original_checkpoint_matches_original_model(original, rng):
  _, model, path = original
  # 252x308: the original asserts multiples of 14; non-square, so the +0.1 rule is exercised.
  x = rng.standard_normal((1, 252, 308, 3)).astype(np.float32)
  with torch.no_grad():
    ref = model(torch.from_numpy(x).permute(0, 3, 1, 2)).numpy()
  net, variables = depth_anything_v2(path, head='relative')
  assert net.pos_embed_interpolation == 'original'
  assert net.backbone_config == dinov2.VARIANTS['vits']
  out = np.asarray(jax.jit(net.apply)(variables, jnp.asarray(x)))
  assert out.shape == ref.shape == (1, 252, 308)
  assert ref.std() > 0.05 * np.abs(ref).max()
  np.testing.assert_array_less(np.abs(out - ref).max(), TOL * np.abs(ref).max())


@pytest.mark.parametrize('hw', [(252, 308), (518, 686), (686, 518), (266, 266), (518, 518),
                                (256, 320)])
def test_pos_embed_original_rule_matches_original(original, hw, rng):
  _, model, _ = original
  pos = model.pretrained.pos_embed.detach()
  grid = (hw[0] // 14, hw[1] // 14)
  tokens = torch.zeros(1, 1 + grid[0] * grid[1], pos.shape[-1])
  # The original names its arguments (w, h) but passes (H, W).
  with torch.no_grad():
    ref = model.pretrained.interpolate_pos_encoding(tokens, hw[0], hw[1]).numpy()
  out = dinov2.interpolate_pos_embed(jnp.asarray(pos.numpy()), grid, hw, 'original')
  np.testing.assert_allclose(np.asarray(out), ref, rtol=0, atol=1e-6)


@pytest.mark.parametrize('hw', [(480, 640), (300, 200), (518, 518)])
def test_preprocessing_matches_image2tensor(original, hw, rng):
  dpt, _, _ = original
  bgr = rng.integers(0, 256, (*hw, 3), dtype=np.uint8)
  ref, size = dpt.DepthAnythingV2.image2tensor(None, bgr, 518)
  rgb01 = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) / 255.0
  out = depth_anything.preprocess_for_depth_anything(rgb01)
  assert size == hw
  assert out.shape == tuple(ref.permute(0, 2, 3, 1).shape)
  np.testing.assert_allclose(out, ref.permute(0, 2, 3, 1).numpy(), rtol=0, atol=1e-6)



def test_postprocessing_matches_infer_image(rng):
  disparity = rng.uniform(0, 3, (2, 37 * 14, 49 * 14)).astype(np.float32)
  ref = torch.nn.functional.interpolate(torch.from_numpy(disparity)[:, None], (480, 640),
                                        mode='bilinear', align_corners=True)[:, 0].numpy()
  out = depth_anything.postprocess_relative_depth(jnp.asarray(disparity), (480, 640))
  np.testing.assert_allclose(np.asarray(out), ref, rtol=0, atol=1e-5)
