"""The synthetic set: determinism, layout, and geometric consistency of frames, depth and poses."""

import json

import cv2
import ml_collections
import numpy as np
import pytest

from endofast3r_jax.data import scared, splits, synthetic
from endofast3r_jax.data.errors import DataError


@pytest.fixture(scope='module')
def root(tmp_path_factory):
  path = tmp_path_factory.getbasetemp() / 'synthetic_3x6'
  if not synthetic.is_generated(path):
    synthetic.generate(path, sequences=3, frames=6, seed=0, workers=1)
  return path


def test_deterministic_by_seed(tmp_path):
  for name, seed in (('a', 3), ('b', 3), ('c', 4)):
    synthetic.generate(tmp_path / name, sequences=1, frames=3, seed=seed, height=32, width=40)
  read = lambda name: cv2.imread(str(scared.image_path(tmp_path / name, 'dataset1/keyframe1', 2)))
  np.testing.assert_array_equal(read('a'), read('b'))
  assert not np.array_equal(read('a'), read('c'))


def test_layout_splits_and_gt_files(root):
  for s in (1, 2, 3):
    assert scared.image_path(root, f'dataset{s}/keyframe1', 1).is_file()
  roles = {r: splits.read_split(root / 'splits' / f'{r}_files.txt') for r in ('train', 'val', 'test')}
  assert {l.folder for l in roles['train']} == {'dataset1/keyframe1'}
  assert {l.folder for l in roles['test']} == {'dataset3/keyframe1'}
  assert [l.frame for l in roles['val']] == [2, 3, 4, 5]
  gt = np.load(root / 'splits' / 'gt_depths.npz')['data']
  assert gt.shape == (4, 256, 320) and gt.dtype == np.float32
  np.testing.assert_array_equal(gt[1], synthetic.read_depth(root, roles['test'][1]))
  valid = gt[gt > 0]
  # Depth < MAX_DEPTH is kept; the uint16 PNG's 1 / DEPTH_SCALE mm steps can round it up to it.
  assert (gt > 0).mean() > 0.8 and 5 < valid.min() and valid.max() <= synthetic.MAX_DEPTH
  seq = splits.read_split(root / 'splits' / 'test_files_sequence1.txt')
  assert [l.frame for l in seq] == [1, 2, 3, 4, 5] and seq[0].folder == 'dataset3/keyframe1'
  rel = np.load(root / 'splits' / 'gt_poses_sq1.npz')['data']
  c = np.load(synthetic.poses_path(root, 'dataset3/keyframe1'))['cam_to_world']
  assert rel.shape == (5, 4, 4) and rel.dtype == np.float32
  np.testing.assert_allclose(c[0] @ rel[0] @ rel[1], c[2], atol=1e-4)


def test_frames_depth_and_pose_agree_geometrically(root):
  """Warping frame n+1 into frame n with GT depth, K and GT pose reproduces frame n."""
  folder, n = 'dataset2/keyframe1', 3
  k, k_inv = scared.intrinsics(256, 320)
  target = cv2.imread(str(scared.image_path(root, folder, n))).astype(np.float32)
  source = cv2.imread(str(scared.image_path(root, folder, n + 1))).astype(np.float32)
  depth = synthetic.read_depth(root, splits.SplitLine(folder, n, 'l'))
  c = np.load(synthetic.poses_path(root, folder))['cam_to_world']
  g = np.linalg.inv(c[n - 1]) @ c[n]  # camera n+1 → camera n, the gt_poses convention
  ys, xs = np.mgrid[0:256, 0:320]
  pix = np.stack([xs, ys, np.ones_like(xs)], -1).reshape(-1, 3).astype(np.float64)
  points = depth.reshape(-1, 1) * (pix @ k_inv.T)

  def warp_error(source_from_target):
    moved = points @ source_from_target[:3, :3].T + source_from_target[:3, 3]
    proj = moved @ k.T
    with np.errstate(divide='ignore', invalid='ignore'):  # invalid GT pixels have depth 0
      uv = (proj[:, :2] / proj[:, 2:]).reshape(256, 320, 2).astype(np.float32)
    warped = cv2.remap(source, uv[..., 0], uv[..., 1], cv2.INTER_LINEAR)
    inside = ((depth > 0) & (uv[..., 0] > 2) & (uv[..., 0] < 317) & (uv[..., 1] > 2)
              & (uv[..., 1] < 253))
    assert inside.mean() > 0.7
    # The light moves with the camera: compare after one global exposure ratio.
    gain = target[inside].sum() / warped[inside].sum()
    return np.abs(gain * warped - target)[inside].mean()

  right, inverted = warp_error(np.linalg.inv(g)), warp_error(g)
  still = warp_error(np.eye(4))
  assert right < 1.5, right  # grey levels of 255
  assert right < 0.25 * still and right < 0.25 * inverted, (right, still, inverted)


def test_command_line_help(capsys):
  with pytest.raises(SystemExit) as info:
    synthetic.main(['--help'])
  assert info.value.code == 0
  out = capsys.readouterr().out
  assert '--sequences' in out and '--frames' in out and '--seed' in out


def test_camera_turns_at_scareds_rate():
  """SCARED's pose-test trajectories turn by a median 0.0032-0.0035 rad per frame."""
  rng = np.random.default_rng(0)
  rates = []
  for _ in range(3):
    tube = synthetic.random_tube(rng, 400.0)
    c2w = synthetic.camera_path(rng, tube, 200)
    rel = np.linalg.inv(c2w[:-1]) @ c2w[1:]
    cos = (np.trace(rel[:, :3, :3], axis1=1, axis2=2) - 1) / 2
    rates.append(np.median(np.arccos(np.clip(cos, -1, 1))))
    assert 0.4 < np.median(np.linalg.norm(rel[:, :3, 3], axis=1)) < 0.8  # mm per frame
  assert 0.002 < np.median(rates) < 0.008


def test_a_set_from_another_generator_version_is_refused(root, tmp_path):
  meta = json.loads((root / synthetic.METADATA).read_text())
  (tmp_path / synthetic.METADATA).write_text(json.dumps({**meta, 'version': 1}))
  config = ml_collections.ConfigDict({'root': str(tmp_path)})
  with pytest.raises(DataError, match='version 1 of the synthetic generator'):
    synthetic.ensure(config)
  config.root = str(root)
  assert synthetic.ensure(config) == root
