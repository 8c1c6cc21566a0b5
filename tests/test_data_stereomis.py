"""StereoMIS: TUM ground truth, the P3 range, relative poses and the loader on a fixture."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endofast3r_jax.data import stereomis, splits
from endofast3r_jax.data.errors import DataError


def write_sequence(root, frames=6, seed=0):
  rng = np.random.default_rng(seed)
  seq = root / 'P3'
  (seq / 'video_frames').mkdir(parents=True)
  quats = Rotation.random(frames, random_state=seed).as_quat()  # scalar-last
  trans = rng.normal(size=(frames, 3)) * 0.01  # metres
  rows = [f'{n} {t[0]} {t[1]} {t[2]} {q[0]} {q[1]} {q[2]} {q[3]}'
          for n, (t, q) in enumerate(zip(trans, quats), start=1)]
  (seq / 'groundtruth.txt').write_text('# stamp tx ty tz qx qy qz qw\n' + '\n'.join(rows))
  (seq / 'StereoCalibration.ini').write_text(
      '[StereoLeft]\nres_x = 1280\nres_y = 1024\nfc_x = 1000\nfc_y = 1010\ncc_x = 640\n'
      'cc_y = 500\n')
  for n in range(1, frames + 1):
    cv2.imwrite(str(seq / 'video_frames' / f'{n:06d}l.png'),
                rng.integers(0, 255, (512, 640, 3), np.uint8))
  c = np.tile(np.eye(4), (frames, 1, 1))
  c[:, :3, :3] = Rotation.from_quat(quats).as_matrix()
  c[:, :3, 3] = trans * 1000
  return c


def test_groundtruth_to_mm_poses_and_relative_convention(tmp_path):
  c = write_sequence(tmp_path)
  poses = stereomis.read_groundtruth(tmp_path / 'P3' / 'groundtruth.txt')
  np.testing.assert_allclose(poses, c, atol=1e-9)
  rel = stereomis.relative_poses(poses, 2, 5)
  assert rel.shape == (3, 4, 4)
  np.testing.assert_allclose(c[1] @ rel[0], c[2], atol=1e-4)  # C_n G_n = C_{n+1}
  with pytest.raises(DataError, match='frame 9 needs more'):
    stereomis.relative_poses(poses, 2, 9)


def test_loader_shapes_intrinsics_and_pose_gt(tmp_path):
  c = write_sequence(tmp_path)
  split = tmp_path / 'p3.txt'
  stereomis.main(['write-split', '--out', str(split), '--first', '2', '--last', '5'])
  lines = splits.read_split(split)
  assert [(l.folder, l.frame) for l in lines] == [('P3', 2), ('P3', 3), ('P3', 4)]
  data = stereomis.StereoMISDataset(tmp_path, lines, (0, 1), 256, 320, with_pose=True)
  sample = data.load(0)
  assert sample['frames'].shape == (2, 256, 320, 3)
  np.testing.assert_allclose(sample['K'][0], [1000 / 4, 0, 640 / 4], rtol=1e-6)
  np.testing.assert_allclose(sample['K'][1], [0, 1010 / 4, 500 / 4], rtol=1e-6)
  np.testing.assert_allclose(sample['pose_gt'][1], np.linalg.inv(c[2]) @ c[1], atol=1e-4)


def test_default_range_and_bad_inputs(tmp_path):
  assert stereomis.LAST - stereomis.FIRST + 1 == 1201
  write_sequence(tmp_path)
  gt = tmp_path / 'P3' / 'groundtruth.txt'
  gt.write_text(gt.read_text() + '\n7 1 2 3\n')
  with pytest.raises(DataError, match=r'groundtruth\.txt:8: expected'):
    stereomis.read_groundtruth(gt)
  frame = tmp_path / 'P3' / 'video_frames' / '000003l.png'
  cv2.imwrite(str(frame), np.zeros((256, 256, 3), np.uint8))
  line = splits.SplitLine('P3', 3, 'l', 'p3.txt', 2)
  with pytest.raises(DataError, match=r'000003l\.png: image is 256x256.*p3\.txt:2'):
    stereomis.StereoMISDataset(tmp_path, [line], (0,), 256, 320).load(0)
