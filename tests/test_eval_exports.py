"""Exports (TUM, PLY, colour maps, plots) and the report table, read back with standard readers."""

import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endofast3r_jax.data import stereomis
from endofast3r_jax.evaluation import exports
from endofast3r_jax.evaluation import pose_metrics
from endofast3r_jax.evaluation import report


def _trajectory(rng, n=12):
  rel = np.tile(np.eye(4), (n, 1, 1))
  rel[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.05, (n, 3))).as_matrix()
  rel[:, :3, 3] = rng.normal(0, 1.0, (n, 3))
  return pose_metrics.chain_poses(rel)


def read_ply(path):
  """A minimal PLY reader written from the format spec: header lines, then binary records."""
  with open(path, 'rb') as f:
    assert f.readline() == b'ply\n'
    header, props = {}, []
    while True:
      line = f.readline().decode('ascii').strip()
      if line == 'end_header':
        break
      key, *rest = line.split()
      if key == 'format':
        header['format'] = rest[0]
      elif key == 'element':
        header['count'] = int(rest[1])
      elif key == 'property':
        props.append((rest[1], {'float': '<f4', 'uchar': 'u1'}[rest[0]]))
    data = np.frombuffer(f.read(), dtype=props, count=header['count'])
  return header, data


def test_tum_round_trip_and_format(tmp_path, rng):
  c2w = _trajectory(rng)
  path = tmp_path / 'traj.tum'
  exports.write_tum(str(path), c2w, timestamps=np.arange(len(c2w)) * 0.5)
  rows = [l.split() for l in path.read_text().splitlines() if not l.startswith('#')]
  assert all(len(r) == 8 for r in rows) and len(rows) == len(c2w)
  q = np.array([float(v) for v in rows[3][4:]])
  # Scalar-last (x, y, z, w), as evo's TUM reader expects.
  np.testing.assert_allclose(np.abs(q), np.abs(Rotation.from_matrix(c2w[3, :3, :3]).as_quat()),
                             atol=1e-8)
  stamps, back = stereomis.read_tum(str(path))
  np.testing.assert_allclose(stamps, np.arange(len(c2w)) * 0.5)
  np.testing.assert_allclose(back, c2w, atol=1e-7)


def test_read_tum_names_bad_line(tmp_path):
  path = tmp_path / 'bad.txt'
  path.write_text('# c\n0 0 0 0 0 0 0 1\n1 2 3\n')
  with pytest.raises(ValueError, match='bad.txt:3'):
    stereomis.read_tum(str(path))


def test_ply_points_in_world_frame(tmp_path):
  depth = np.full((6, 8), 2.0, np.float32)
  image = np.zeros((6, 8, 3), np.float32)
  image[..., 0] = 1.0
  k = np.array([[4.0, 0, 4.0], [0, 4.0, 3.0], [0, 0, 1]])
  pose = np.eye(4)
  pose[:3, 3] = (10.0, 0.0, 0.0)
  points, colours = exports.fuse_point_cloud([depth], [image], k, pose[None], stride=2)
  assert points.shape == (12, 3)
  # Pixel (row 0, col 0): ray ((0 - 4) / 4, (0 - 3) / 4, 1) * 2, shifted by the pose.
  np.testing.assert_allclose(points[0], [10.0 - 2.0, -1.5, 2.0])
  path = tmp_path / 'cloud.ply'
  exports.write_ply(str(path), points, colours)
  header, data = read_ply(path)
  assert header == {'format': 'binary_little_endian', 'count': 12}
  np.testing.assert_allclose(np.stack([data['x'], data['y'], data['z']], 1), points, rtol=1e-6)
  assert (data['red'] == 255).all() and (data['green'] == 0).all()


def test_colour_map_png_opens_with_cv2(tmp_path, rng):
  disp = rng.uniform(0.1, 1.0, (16, 20)).astype(np.float32)
  path = tmp_path / 'd.png'
  exports.save_depth_png(str(path), disp)
  img = cv2.imread(str(path))
  assert img.shape == (16, 20, 3) and img.dtype == np.uint8
  # Brighter for nearer (larger disparity) in the perceptual map.
  rgb = exports.colorize_disparity(disp)
  lum = rgb.astype(float).sum(-1)
  assert lum[np.unravel_index(disp.argmax(), disp.shape)] > lum[np.unravel_index(disp.argmin(),
                                                                                 disp.shape)]


def test_trajectory_plot_png(tmp_path, rng):
  gt = _trajectory(rng)
  pred = gt.copy()
  pred[:, :3, 3] *= 0.25
  path = tmp_path / 't.png'
  scale = exports.plot_trajectory(str(path), pred, gt, title='t')
  assert scale == pytest.approx(4.0)
  img = cv2.imread(str(path))
  assert img is not None and img.shape[0] > 100 and img.shape[1] > 300


def test_report_table_and_json(tmp_path):
  results = {
      'depth': {'SCARED': {'abs_rel': 0.05, 'sq_rel': 0.35, 'rmse': 4.5, 'a1': 0.98}},
      'pose': {'SCARED': {'1': {'ate_mean': 0.07, 'ate_std': 0.05, 're_mean': 0.01,
                                're_std': 0.0, 'num_snippets': 409},
                          '2': {'ate_mean': 0.04, 'ate_std': 0.02, 're_mean': 0.01,
                                're_std': 0.0, 'num_snippets': 832}}},
      'total_m': 24.9, 'train_m': 2.93, 'speed_ms': 19.1,
  }
  rows = report.rows_from_results(results, 'ours')
  table = report.table1_markdown(rows)
  lines = table.splitlines()
  assert lines[0].startswith('| Dataset | Method | AbsRel')
  assert '| SCARED | ours | 0.050 | 0.350 | 4.500 | 0.980 | 0.0700 | 0.0400 | 24.90 | 2.93 | 19.1 |' \
      in lines
  assert any(l.startswith('| SCARED 1 | ours | 0.0700 | 0.0500 |') for l in lines)
  path = tmp_path / 'r.json'
  report.write_json(str(path), {'x': np.float32(1.5), 'a': np.arange(3)})
  assert json.loads(path.read_text()) == {'a': [0, 1, 2], 'x': 1.5}
