"""Dataset protocols on tiny fixture layouts with stand-in predictors (no networks)."""

import cv2
import ml_collections
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endofast3r_jax.data import hamlyn
from endofast3r_jax.data import images
from endofast3r_jax.data import stereomis
from endofast3r_jax.evaluation import baselines
from endofast3r_jax.evaluation import exports
from endofast3r_jax.evaluation import protocols
from endofast3r_jax.evaluation.protocols import Predictor


def _config(root, **data):
  return ml_collections.ConfigDict({
      'data': {'root': str(root), 'height': 16, 'width': 20, 'num_workers': 2, **data},
      'eval': {'batch_size': 3, 'min_depth': 1e-3, 'max_depth': 150.0, 'snippet_length': 5},
  })


def _constant_depth(images):
  return np.full(images.shape[:3], 0.02, np.float32)


def test_hamlyn_enumeration_crop_and_metrics(tmp_path, rng):
  expected = []
  for seq, (h, w) in (('rectified01', (24, 32)), ('rectified14', (28, 720))):
    for d in ('image01', 'image02', 'depth01', 'depth02'):
      (tmp_path / seq / d).mkdir(parents=True)
    for i in range(3):
      stem = f'{i:010d}'
      gt = rng.integers(0, 140, (h, w)).astype(np.uint16)
      image = rng.integers(0, 255, (h, w, 3)).astype(np.uint8)
      cv2.imwrite(str(tmp_path / seq / 'image01' / f'{stem}.jpg'), image)
      cv2.imwrite(str(tmp_path / seq / 'depth01' / f'{stem}.png'), gt)
      if i == 2:
        continue  # no right-view files: not a valid EndoDAC frame
      cv2.imwrite(str(tmp_path / seq / 'image02' / f'{stem}.jpg'), image)
      cv2.imwrite(str(tmp_path / seq / 'depth02' / f'{stem}.png'), gt)
      g = gt.astype(np.float32)
      if seq == 'rectified14':
        g = g[:, 180:590]
      g = g[(g > 1e-3) & (g < 150)]
      expected.append(np.mean(np.abs(g - np.median(g)) / g))
  (tmp_path / 'calibration').mkdir()  # ignored: holds no image01
  lines = hamlyn.enumerate_frames(tmp_path)
  assert [(l.folder, l.frame) for l in lines] == [
      ('rectified01', 0), ('rectified01', 1), ('rectified14', 0), ('rectified14', 1)]
  data = hamlyn.HamlynDataset(tmp_path, lines, (0,), 16, 20, resize=images.resize_lanczos)
  (image,), _ = data.frames(2)
  gt = data.depth(2)
  assert image.shape == (16, 20, 3) and gt.shape == (28, 410)
  res = protocols.hamlyn_depth(Predictor('const', depth=_constant_depth), _config(tmp_path),
                               log=lambda _: None)
  assert res['num_frames'] == 4
  assert res['abs_rel'] == pytest.approx(np.mean(expected), rel=1e-5)


def test_stereomis_gt_conversion_and_ate(tmp_path, rng):
  seq = tmp_path / 'P3'
  (seq / 'video_frames').mkdir(parents=True)
  n = 12
  c2w = np.tile(np.eye(4), (n, 1, 1))
  c2w[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.1, (n, 3))).as_matrix()
  c2w[:, :3, 3] = np.cumsum(rng.normal(0, 0.002, (n, 3)), 0)  # metres
  exports.write_tum(str(seq / 'groundtruth.txt'), c2w, timestamps=np.arange(1, n + 1))
  for k in range(3, 10):  # frame k is a flat image of grey level 20 k
    cv2.imwrite(str(seq / 'video_frames' / f'{k:06d}l.png'), np.full((32, 40, 3), 20 * k, np.uint8))
  gt = stereomis.relative_poses(stereomis.read_groundtruth(seq / 'groundtruth.txt'), 3, 9)
  # G_n = C_n^-1 C_n+1 with translations in mm; frame n is line n.
  c_mm = c2w.copy()
  c_mm[:, :3, 3] *= 1000.0
  np.testing.assert_allclose(gt[0], np.linalg.inv(c_mm[3 - 1]) @ c_mm[4 - 1], atol=1e-6)
  assert gt.shape == (6, 4, 4)

  calls = []
  chained = [np.eye(4)]  # C_3^-1 C_k from the GT relative poses, k = 3..9
  for relative in gt:
    chained.append(chained[-1] @ relative)
  chained = np.stack(chained)

  def pose(a, b):
    """The GT pose of the frames it is given: frame b -> frame a, C_a^-1 C_b."""
    assert a.shape == b.shape == (len(a), 16, 20, 3)
    frame = lambda images: np.rint(images.mean(axis=(1, 2, 3)) * 255 / 20).astype(int)
    out = np.linalg.inv(chained[frame(a) - 3]) @ chained[frame(b) - 3]
    out[:, :3, 3] *= 0.01  # any global scale scores zero
    calls.extend(frame(a).tolist())
    return out

  config = _config(tmp_path, stereomis={'sequence': 'P3', 'first_frame': 3, 'last_frame': 9})
  res = protocols.stereomis_pose(Predictor('gt', pose=pose), config, log=lambda _: None)
  assert calls == [3, 4, 5, 6, 7, 8] and res['num_snippets'] == 5
  assert res['ate_mean'] == pytest.approx(0.0, abs=1e-9)
  assert res['ate_rmse_sim3'] == pytest.approx(0.0, abs=1e-6)


def test_a_partial_last_batch_is_padded_to_one_shape_and_trimmed(rng):
  """Predictors see ``batch_size`` inputs only (one compile), and the padded copies of the last
  batch leave no trace: the figures are those of a frame-by-frame evaluation."""
  images = rng.uniform(size=(7, 16, 20, 3)).astype(np.float32)
  gts = [rng.uniform(5, 50, size=(16, 20)) for _ in range(7)]
  sizes = []

  def depth(batch):
    sizes.append(len(batch))
    return batch.mean(-1) + 0.01

  def pose(a, b):
    sizes.append(len(a))
    out = np.tile(np.eye(4), (len(a), 1, 1))
    out[:, 0, 3] = a.mean((1, 2, 3)) - b.mean((1, 2, 3))
    return out

  predictor = Predictor('stand-in', depth=depth, pose=pose)
  stats = baselines.ground_truth_stats(gts, min_depth=1e-3, max_depth=150.0)
  run = lambda batch_size: protocols.evaluate_depth_stream(
      predictor, zip(images, gts), stats, batch_size=batch_size, min_depth=1e-3,
      max_depth=150.0, log=lambda _: None)
  batched = run(3)
  assert sizes == [3, 3, 3]
  single = run(1)
  assert batched.keys() == single.keys()
  for key, value in single.items():
    if key != 'baselines':
      np.testing.assert_allclose(batched[key], value, rtol=1e-12, err_msg=key)
  sizes.clear()
  poses = protocols.predict_relative_poses(predictor, zip(images[:-1], images[1:]), batch_size=4)
  assert sizes == [4, 4]
  np.testing.assert_array_equal(
      poses, protocols.predict_relative_poses(predictor, zip(images[:-1], images[1:]),
                                              batch_size=1))
