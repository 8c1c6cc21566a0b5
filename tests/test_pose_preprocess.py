"""Reloc3r input preprocessing: the resize/crop rules, the jit float path and the PIL host path."""

import cv2
import jax
import numpy as np
import pytest
import torch
from PIL import Image
from torch.nn import functional as F

from endofast3r_jax.models.reloc3r import (preprocess_for_reloc3r, preprocess_reloc3r_image,
                                           reloc3r_input_geometry)


@pytest.mark.parametrize('hw, size, expected', [
    ((256, 320), 512, ((410, 512), (5, 0, 400, 512))),  # Endo-FASt3r: 512×400, 800 tokens
    ((480, 640), 512, ((384, 512), (0, 0, 384, 512))),
    ((512, 512), 512, ((512, 512), (64, 0, 384, 512))),  # square → 4:3
    ((720, 1280), 512, ((288, 512), (0, 0, 288, 512))),
    ((256, 320), 224, ((224, 280), (0, 28, 224, 224))),  # short side 224, centre crop
    ((640, 480), 224, ((299, 224), (37, 0, 224, 224))),
])
def test_resize_and_crop_rules(hw, size, expected):
  assert reloc3r_input_geometry(*hw, size=size) == expected


def test_square_ok_keeps_square():
  assert reloc3r_input_geometry(512, 512, 512, square_ok=True) == ((512, 512), (0, 0, 512, 512))


def test_jit_preprocess_matches_torch_bicubic(rng):
  images = rng.uniform(0, 1, (2, 256, 320, 3)).astype(np.float32)
  ours = np.asarray(jax.jit(preprocess_for_reloc3r)(images))
  x = F.interpolate(torch.from_numpy(images).permute(0, 3, 1, 2), size=(410, 512), mode='bicubic',
                    align_corners=False)
  ref = (x.clamp(0, 1)[:, :, 5:405] * 2 - 1).permute(0, 2, 3, 1).numpy()
  assert ours.shape == (2, 400, 512, 3)
  np.testing.assert_allclose(ours, ref, atol=2e-6)


def _smooth_frames(rng, n=2):
  coarse = rng.uniform(0, 1, (n, 16, 20, 3)).astype(np.float32)
  frames = [cv2.resize(c, (320, 256), interpolation=cv2.INTER_CUBIC) for c in coarse]
  return np.stack(frames).clip(0, 1)


def test_host_path_is_the_reference_pil_pipeline(rng):
  """ToPILImage (torch .byte() truncation) → PIL BICUBIC 512×410 → crop → ImgNorm."""
  frame = _smooth_frames(rng, 1)[0]
  quantised = (torch.from_numpy(frame) * 255).byte().numpy()
  pil = Image.fromarray(quantised).resize((512, 410), Image.BICUBIC).crop((0, 5, 512, 405))
  ref = ((torch.from_numpy(np.array(pil)).float() / 255 - 0.5) / 0.5).numpy()
  np.testing.assert_array_equal(preprocess_reloc3r_image(frame), ref)


def test_jit_path_is_close_to_the_pil_reference(rng):
  """Float bicubic without uint8 quantisation: ≲1 grey level on average on smooth frames."""
  frames = _smooth_frames(rng)
  ours = np.asarray(jax.jit(preprocess_for_reloc3r)(frames))
  host = np.stack([preprocess_reloc3r_image(f) for f in frames])
  diff = np.abs(ours - host)
  assert diff.mean() < 2 * 1.0 / 255 and diff.max() < 2 * 4.0 / 255


def test_host_path_downscales_with_lanczos_for_224():
  image = np.zeros((480, 640, 3), np.uint8)
  image[:, 320:] = 255
  out = preprocess_reloc3r_image(image, size=224)
  assert out.shape == (224, 224, 3)
  assert out.min() == -1.0 and out.max() == 1.0
