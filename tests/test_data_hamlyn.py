"""Hamlyn loader on a generated fixture in the Endo-Depth-and-Motion rectified layout."""

import cv2
import numpy as np
import pytest

from endofast3r_jax.data import hamlyn
from endofast3r_jax.data.errors import DataError


@pytest.fixture
def root(tmp_path):
  rng = np.random.default_rng(0)
  for seq, (h, w) in (('rectified04', (36, 45)), ('rectified17', (36, 720))):
    for sub in ('image01', 'image02', 'depth01', 'depth02'):
      (tmp_path / seq / sub).mkdir(parents=True)
    for i in range(3):
      stem = f'{i:010d}'
      image = rng.integers(0, 255, (h, w, 3), np.uint8)
      cv2.imwrite(str(tmp_path / seq / 'image01' / f'{stem}.jpg'), image)
      cv2.imwrite(str(tmp_path / seq / 'image02' / f'{stem}.jpg'), image)
      depth = (np.arange(h * w).reshape(h, w) % 200).astype(np.uint16)
      cv2.imwrite(str(tmp_path / seq / 'depth01' / f'{stem}.png'), depth)
      if not (seq == 'rectified04' and i == 2):  # one frame lacks its right depth
        cv2.imwrite(str(tmp_path / seq / 'depth02' / f'{stem}.png'), depth)
    number = seq[-2:]
    (tmp_path / 'calibration' / number).mkdir(parents=True)
    (tmp_path / 'calibration' / number / 'intrinsics.txt').write_text(
        '400 0 360\n0 410 18\n0 0 1\n')
  return tmp_path


def test_enumeration_follows_endodac_rule(root, tmp_path):
  lines = hamlyn.enumerate_frames(root)
  assert [(l.folder, l.frame) for l in lines] == [
      ('rectified04', 0), ('rectified04', 1), ('rectified17', 0), ('rectified17', 1),
      ('rectified17', 2)]
  out = tmp_path / 'hamlyn.txt'
  hamlyn.main(['write-split', '--root', str(root), '--out', str(out)])
  assert out.read_text().splitlines()[2] == 'rectified17\t0\tl'


def test_crop_resize_depth_and_intrinsics(root):
  lines = hamlyn.enumerate_frames(root)
  data = hamlyn.HamlynDataset(root, lines, (0,), 256, 320, with_depth=True)
  low, high = data.load(0), data.load(2)
  assert low['frames'].shape == high['frames'].shape == (1, 256, 320, 3)
  assert low['depth_gt'].shape == (36, 45)  # sequences <= 13 are not cropped
  depth = (np.arange(36 * 720).reshape(36, 720) % 200).astype(np.float32)
  np.testing.assert_array_equal(high['depth_gt'], depth[:, 180:590])  # mm, no scale
  # K: cx shifted by the crop, then scaled from 410x36 to 320x256.
  np.testing.assert_allclose(high['K'][0], [400 * 320 / 410, 0, (360 - 180) * 320 / 410], rtol=1e-6)
  np.testing.assert_allclose(high['K'][1], [0, 410 * 256 / 36, 18 * 256 / 36], rtol=1e-6)
  assert data.group_key(0) != data.group_key(2)


def test_bad_inputs_name_the_file(root):
  lines = hamlyn.enumerate_frames(root)
  (root / 'rectified04' / 'image01' / '0000000001.jpg').write_bytes(b'garbage')
  data = hamlyn.HamlynDataset(root, lines, (0,), 256, 320)
  with pytest.raises(DataError, match=r'rectified04/image01/0000000001\.jpg: cannot decode'):
    data.load(1)
  (root / 'calibration' / '17' / 'intrinsics.txt').write_text('1 2\n')
  with pytest.raises(DataError, match=r'calibration/17/intrinsics\.txt: expected a 3x3'):
    data.load(2)
