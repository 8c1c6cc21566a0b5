"""Depth and pose metrics: hand-computed cases, invariances, and the EndoDAC predictions
against an independent loop-based computation of the SfMLearner snippet formula."""

import pathlib
import subprocess
import sys

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endofast3r_jax.evaluation import depth_metrics as dm
from endofast3r_jax.evaluation import pose_metrics as pm

REPO = pathlib.Path(__file__).resolve().parents[1]
SPLITS = REPO / 'endofast3r_jax' / 'data' / 'splits' / 'endovis'


# ------------------------------------------------------------------ depth
def _gt(rng, h=24, w=30):
  gt = rng.uniform(20.0, 140.0, (h, w)).astype(np.float32)
  gt[rng.random((h, w)) < 0.2] = 0.0  # holes
  gt[0, 0] = 200.0  # beyond MAX_DEPTH: masked out
  return gt


def test_depth_perfect_prediction_is_zero_error(rng):
  gt = _gt(rng).astype(np.float64)  # float64: 1 / (1 / gt) == gt to 1e-14
  disp = np.where(gt > 0, 1.0 / np.maximum(gt, 1e-3), 1.0)
  res = dm.evaluate_frame(disp, gt)
  np.testing.assert_allclose(res.errors[:4], 0.0, atol=1e-12)
  np.testing.assert_array_equal(res.errors[4:], 1.0)
  assert res.ratio == pytest.approx(1.0, rel=1e-6)


def test_depth_errors_hand_computed():
  gt = np.array([10.0, 20.0, 40.0], np.float32)
  pred = np.array([12.5, 20.0, 20.0], np.float32)
  errors = dm.compute_depth_errors(gt, pred)
  expected = [
      (2.5 / 10 + 0 + 20 / 40) / 3,
      (6.25 / 10 + 0 + 400 / 40) / 3,
      np.sqrt((6.25 + 0 + 400) / 3),
      np.sqrt((np.log(10 / 12.5)**2 + 0 + np.log(2)**2) / 3),
      1 / 3,  # 1.25 is not < 1.25
      2 / 3,
      2 / 3,  # ratio 2 > 1.25^3 = 1.953
  ]
  np.testing.assert_allclose(errors, expected, rtol=1e-6)


def test_depth_metrics_invariant_to_global_scale(rng):
  gt = _gt(rng)
  disp = rng.uniform(0.01, 0.05, (12, 15)).astype(np.float32)  # lower resolution than gt
  base = dm.evaluate_frame(disp, gt)
  for scale in (1e-2, 3.7, 250.0):
    scaled = dm.evaluate_frame(disp * np.float32(scale), gt)
    np.testing.assert_allclose(scaled.errors, base.errors, rtol=2e-5)
    assert scaled.ratio == pytest.approx(base.ratio * scale, rel=1e-5)


def test_depth_matches_reference_procedure(rng):
  """Resize, mask, median-scale, clip, average over images, written out step by step."""
  gts = [_gt(rng), _gt(rng, 20, 28)]
  disps = [rng.uniform(0.005, 0.2, (8, 10)).astype(np.float32) for _ in gts]
  rows = []
  for disp, gt in zip(disps, gts):
    depth = 1.0 / cv2.resize(disp, (gt.shape[1], gt.shape[0]))
    mask = (gt > 1e-3) & (gt < 150)
    p, g = depth[mask], gt[mask]
    p = np.clip(p * (np.median(g) / np.median(p)), 1e-3, 150)
    th = np.maximum(g / p, p / g)
    rows.append([np.mean(np.abs(g - p) / g), np.mean((g - p)**2 / g), np.sqrt(np.mean((g - p)**2)),
                 np.sqrt(np.mean((np.log(g) - np.log(p))**2)), np.mean(th < 1.25),
                 np.mean(th < 1.25**2), np.mean(th < 1.25**3)])
  summary = dm.evaluate_depth(disps, gts)
  np.testing.assert_allclose([summary[k] for k in dm.METRIC_NAMES], np.mean(rows, 0), rtol=1e-6)
  assert summary['num_frames'] == 2


def test_depth_skips_frames_without_ground_truth(rng):
  acc = dm.DepthAccumulator()
  acc.add(np.full((4, 5), 0.1, np.float32), np.zeros((8, 10), np.float32))
  acc.add(np.full((4, 5), 0.1, np.float32), _gt(rng, 8, 10))
  with pytest.warns(UserWarning, match='1 image'):
    summary = acc.summary()
  assert summary['num_frames'] == 1 and summary['skipped'] == 1


# ------------------------------------------------------------------ pose
def _random_relative_poses(rng, n):
  poses = np.tile(np.eye(4), (n, 1, 1))
  poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.01, (n, 3))).as_matrix()
  poses[:, :3, 3] = rng.normal(0, 0.3, (n, 3))
  return poses


def _reference_snippet_metrics(pred, gt, track_length=5):
  """SfMLearner's snippet ATE / RE written as plain loops (docs/evaluation.md)."""
  def chain(poses):
    c = np.eye(4)
    out = [c]
    for t in poses:
      c = c @ t
      out.append(c)
    return np.array(out)

  ates, res = [], []
  for i in range(len(gt) - 1):
    p = chain(pred[i:i + track_length - 1].astype(np.float64))
    g = chain(gt[i:i + track_length - 1].astype(np.float64))
    pxyz = p[:, :3, 3] + (g[0, :3, 3] - p[0, :3, 3])
    gxyz = g[:, :3, 3]
    s = np.sum(gxyz * pxyz) / np.sum(pxyz**2)
    ates.append(np.sqrt(np.sum((s * pxyz - gxyz)**2)) / len(gxyz))
    angles = []
    for rp, rg in zip(p[:, :3, :3], g[:, :3, :3]):
      r = rp @ np.linalg.inv(rg)
      sin = np.linalg.norm([r[0, 1] - r[1, 0], r[1, 2] - r[2, 1], r[0, 2] - r[2, 0]])
      angles.append(np.arctan2(sin, np.trace(r) - 1))
    res.append(np.mean(angles))
  return np.mean(ates), np.std(ates), np.mean(res), np.std(res)


def test_pose_perfect_prediction_is_zero_error(rng):
  gt = _random_relative_poses(rng, 12)
  res = pm.evaluate_relative_poses(gt, gt)
  assert res['ate_mean'] == pytest.approx(0.0, abs=1e-12)
  assert res['re_mean'] == pytest.approx(0.0, abs=1e-7)
  assert res['num_snippets'] == 11


def test_ate_invariant_to_prediction_scale(rng):
  gt = _random_relative_poses(rng, 20)
  pred = _random_relative_poses(rng, 20)
  base = pm.evaluate_relative_poses(pred, gt)
  for scale in (1e-3, 0.5, 40.0):
    scaled = pred.copy()
    scaled[:, :3, 3] *= scale
    res = pm.evaluate_relative_poses(scaled, gt)
    np.testing.assert_allclose(res['ate'], base['ate'], rtol=1e-9)
    np.testing.assert_allclose(res['re'], base['re'], rtol=1e-12)


def test_ate_hand_computed():
  """Two gt steps of 1 along x against pred steps of 2 along x then y, by hand."""
  def translation(x, y, z):
    t = np.eye(4)
    t[:3, 3] = (x, y, z)
    return t
  gt = np.stack([translation(1, 0, 0), translation(1, 0, 0)])
  pred = np.stack([translation(2, 0, 0), translation(0, 2, 0)])
  res = pm.evaluate_relative_poses(pred, gt)
  # Snippet 0: points gt (0,1,2)x, pred (0,0),(2,0),(2,2); s = (2+4)/(4+8) = 1/2;
  # errors (0,0),(0,0),(-1,1): sqrt(2)/3. N = 2 poses give N - 1 = 1 snippet.
  np.testing.assert_allclose(res['ate'], [np.sqrt(2) / 3], atol=1e-12)


def test_pose_vectorised_matches_loops_on_random_poses(rng):
  pred, gt = _random_relative_poses(rng, 17), _random_relative_poses(rng, 17)
  res = pm.evaluate_relative_poses(pred, gt)
  ref = _reference_snippet_metrics(pred, gt)
  np.testing.assert_allclose([res['ate_mean'], res['ate_std'], res['re_mean'], res['re_std']],
                             ref, rtol=1e-10)


@pytest.mark.parametrize('seq', [1, 2])
def test_endodac_published_predictions(seq):
  pred = np.load(SPLITS / f'endodac_pred_poses_sq{seq}.npz')['data']
  gt = np.load(SPLITS / f'gt_poses_sq{seq}.npz')['data']
  res = pm.evaluate_relative_poses(pred, gt)
  ref = _reference_snippet_metrics(pred, gt)
  np.testing.assert_allclose([res['ate_mean'], res['ate_std'], res['re_mean'], res['re_std']],
                             ref, rtol=0, atol=1e-6)
  # The released EndoDAC predictions score close to the EndoDAC paper (0.0741 / 0.0512).
  assert res['ate_mean'] == pytest.approx({1: 0.0741, 2: 0.0512}[seq], abs=0.005)


def test_eval_pose_cli_prints_ate():
  pred = SPLITS / 'endodac_pred_poses_sq1.npz'
  gt = SPLITS / 'gt_poses_sq1.npz'
  out = subprocess.run([sys.executable, str(REPO / 'eval.py'), 'pose', f'--pred={pred}',
                        f'--gt={gt}'], capture_output=True, text=True, check=True, cwd=REPO)
  ref = _reference_snippet_metrics(np.load(pred)['data'], np.load(gt)['data'])
  assert f'ATE {ref[0]:.4f} ± {ref[1]:.4f}' in out.stdout
  assert f'RE {ref[2]:.4f}' in out.stdout


def test_aligned_ate_recovers_similarity_transform(rng):
  gt = pm.chain_poses(_random_relative_poses(rng, 30))
  rot = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
  pred = gt.copy()
  pred[:, :3, 3] = 0.25 * gt[:, :3, 3] @ rot.T + np.array([1.0, 2.0, 3.0])
  assert pm.aligned_ate_rmse(pred, gt) == pytest.approx(0.0, abs=1e-9)
  assert pm.aligned_ate_rmse(pred, gt, with_scale=False) > 0.1
