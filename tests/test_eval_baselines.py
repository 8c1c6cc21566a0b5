"""Sanity baselines and the image-dependence figure, against numpy written out in the tests."""

import cv2
import numpy as np
import pytest

from endofast3r_jax.evaluation import baselines
from endofast3r_jax.evaluation import protocols
from endofast3r_jax.evaluation import report
from endofast3r_jax.evaluation.protocols import Predictor
from tests.test_eval_metrics import _random_relative_poses
from tests.test_eval_metrics import _reference_snippet_metrics

H, W = 12, 16
LIMITS = {'min_depth': 1e-3, 'max_depth': 150.0}


def _gts(rng, n=5, h=H, w=W):
  """Depths with holes, a pixel never valid, a pixel out of range and a few always valid."""
  gts = rng.uniform(10.0, 120.0, (n, h, w)).astype(np.float32)
  gts[rng.random((n, h, w)) < 0.25] = 0.0
  gts[:, 0, 0] = 0.0  # never valid
  gts[1, 0, 1] = 400.0  # out of range in one frame
  gts[:, h // 2, :4] = rng.uniform(10.0, 120.0, (n, 4))  # valid in every frame
  return gts


def _independent_spread(maps, always):
  """mean_p std_i(x) / mean_p mean_i(x), x_i = map_i / median(map_i) on the always-valid pixels."""
  x = np.stack([m[always] / np.median(m[always]) for m in np.asarray(maps, np.float64)])
  return np.mean(np.std(x, axis=0)) / np.mean(np.mean(x, axis=0))


def _stream(predictor, gts, **kw):
  samples = [(np.zeros((4, 5, 3), np.float32), gt) for gt in gts]
  stats = baselines.ground_truth_stats(iter(gts), **LIMITS)
  return protocols.evaluate_depth_stream(predictor, samples, stats, batch_size=2,
                                         log=lambda _: None, **LIMITS, **kw)


def _lookup_predictor(maps):
  """Returns ``maps`` in order, one per image (a stand-in for a network)."""
  served = []

  def depth(images):
    out = maps[len(served):len(served) + len(images)]
    served.extend(range(len(images)))
    return out

  return Predictor('lookup', depth=depth)


def test_image_blind_map_is_the_per_pixel_mean_inverse_gt(rng):
  gts = _gts(rng)
  valid = (gts > 1e-3) & (gts < 150.0)
  inv = np.where(valid, 1.0 / np.where(valid, gts, 1.0), np.nan)
  with np.errstate(invalid='ignore'), pytest.warns(RuntimeWarning, match='Mean of empty slice'):
    expected = np.nanmean(inv, axis=0)
  expected[np.isnan(expected)] = np.nanmean(inv)
  stats = baselines.ground_truth_stats(iter(gts), **LIMITS)
  np.testing.assert_allclose(stats.mean_inverse_depth[(H, W)], expected, rtol=1e-6)
  np.testing.assert_array_equal(stats.always_valid[(H, W)], valid.all(axis=0))
  assert stats.mean_inverse_depth[(H, W)][0, 0] == pytest.approx(np.nanmean(inv), rel=1e-6)


def test_image_blind_baseline_is_scored_like_a_prediction(rng):
  """Its metrics: 1 / map, median-scaled per image, clipped, errors averaged over images."""
  gts = _gts(rng)
  res = _stream(Predictor('c', depth=lambda im: np.ones(im.shape[:3], np.float32)), gts)
  blind = baselines.ground_truth_stats(iter(gts), **LIMITS).mean_inverse_depth[(H, W)]
  abs_rel, a1 = [], []
  for gt in gts:
    mask = (gt > 1e-3) & (gt < 150.0)
    p, g = 1.0 / blind[mask], gt[mask]
    p = np.clip(p * np.median(g) / np.median(p), 1e-3, 150.0)
    abs_rel.append(np.mean(np.abs(g - p) / g))
    a1.append(np.mean(np.maximum(g / p, p / g) < 1.25))
  got = res['baselines']['mean_gt_inverse_depth']
  assert got['abs_rel'] == pytest.approx(np.mean(abs_rel), rel=1e-5)
  assert got['a1'] == pytest.approx(np.mean(a1))
  assert got['pred_spread'] == 0.0 and got['num_frames'] == len(gts)


def test_gt_inverse_depth_predictor_scores_zero_and_spread_ratio_one(rng):
  gts = _gts(rng).astype(np.float64)
  maps = np.where(gts > 0, 1.0 / np.maximum(gts, 1e-3), 1.0)
  res = _stream(_lookup_predictor(maps), gts)
  assert res['abs_rel'] == pytest.approx(0.0, abs=1e-12) and res['a1'] == 1.0
  always = ((gts > 1e-3) & (gts < 150.0)).all(axis=0)
  expected = _independent_spread(maps, always)
  assert expected > 0.05
  assert res['gt_spread'] == pytest.approx(expected, rel=1e-9)
  assert res['pred_spread'] == pytest.approx(expected, rel=1e-9)
  assert res['spread_ratio'] == pytest.approx(1.0, rel=1e-9)


def test_spread_is_taken_after_resizing_to_the_gt_size(rng):
  gts = _gts(rng)
  maps = rng.uniform(0.01, 0.1, (len(gts), H // 2, W // 2)).astype(np.float32)
  res = _stream(_lookup_predictor(maps), gts, with_baselines=False)
  always = ((gts > 1e-3) & (gts < 150.0)).all(axis=0)
  resized = [cv2.resize(m, (W, H), interpolation=cv2.INTER_LINEAR) for m in maps]
  assert res['pred_spread'] == pytest.approx(_independent_spread(resized, always), rel=1e-6)
  inverse_gt = [1.0 / np.maximum(gt.astype(np.float64), 1e-3) for gt in gts]
  assert res['gt_spread'] == pytest.approx(_independent_spread(inverse_gt, always), rel=1e-6)
  assert 'baselines' not in res


def test_constant_predictor_has_zero_spread_and_equals_the_constant_baseline(rng):
  gts = _gts(rng)
  res = _stream(Predictor('c', depth=lambda im: np.full(im.shape[:3], 0.37, np.float32)), gts)
  assert res['pred_spread'] == 0.0 and res['spread_ratio'] == 0.0
  const = res['baselines']['constant']
  for key in ('abs_rel', 'sq_rel', 'rmse', 'rmse_log', 'a1', 'a2', 'a3'):
    assert const[key] == pytest.approx(res[key], rel=1e-6), key
  assert const['pred_spread'] == 0.0 and const['gt_spread'] == res['gt_spread'] > 0.0


def test_ground_truths_of_two_sizes_get_one_map_each(rng):
  small, large = _gts(rng, 3), _gts(rng, 2, 10, 20)
  stats = baselines.ground_truth_stats(iter([small[0], large[0], small[1], large[1], small[2]]),
                                       **LIMITS)
  for gts in (small, large):
    shape = gts.shape[1:]
    valid = (gts > 1e-3) & (gts < 150.0)
    both = valid.all(axis=0)
    np.testing.assert_allclose(stats.mean_inverse_depth[shape][both],
                               np.mean(1.0 / gts[:, both], axis=0), rtol=1e-6)
    np.testing.assert_array_equal(stats.always_valid[shape], both)


def _translation_rmse_about_centroid(relative):
  c = np.eye(4)
  xyz = [c[:3, 3]]
  for t in relative:
    c = c @ t
    xyz.append(c[:3, 3])
  xyz = np.array(xyz)
  return np.sqrt(np.mean(np.sum((xyz - xyz.mean(0))**2, axis=1)))


def test_pose_baselines_through_the_snippet_code(rng):
  gt = _random_relative_poses(rng, 15)
  res = protocols.score_trajectory(_random_relative_poses(rng, 15), gt)
  forward = np.tile(np.eye(4), (15, 1, 1))
  forward[:, 2, 3] = 1.0
  ref = _reference_snippet_metrics(forward, gt)
  got = res['baselines']['constant_forward']
  np.testing.assert_allclose([got['ate_mean'], got['ate_std'], got['re_mean'], got['re_std']],
                             ref, rtol=1e-10)
  # Identity: no motion, so every scale fits equally and each snippet's ATE is the root of
  # the summed squared GT displacements from its first point, over its point count.
  ates, res_ = [], []
  for i in range(len(gt) - 1):
    c, xyz, angles = np.eye(4), [np.zeros(3)], [0.0]
    for t in gt[i:i + 4]:
      c = c @ t
      xyz.append(c[:3, 3])
      angles.append(np.arccos(np.clip((np.trace(c[:3, :3]) - 1) / 2, -1, 1)))
    ates.append(np.sqrt(np.sum(np.square(xyz))) / len(xyz))
    res_.append(np.mean(angles))
  ident = res['baselines']['identity']
  assert ident['ate_mean'] == pytest.approx(np.mean(ates), rel=1e-10)
  assert ident['re_mean'] == pytest.approx(np.mean(res_), rel=1e-6)
  assert ident['ate_rmse_sim3'] == pytest.approx(_translation_rmse_about_centroid(gt), rel=1e-10)


def test_baseline_rows_in_the_rendered_table():
  depth = {'abs_rel': 0.05, 'sq_rel': 0.35, 'rmse': 4.5, 'a1': 0.98, 'pred_spread': 0.1,
           'gt_spread': 0.2, 'spread_ratio': 0.5}

  def traj(ate):
    return {'ate_mean': ate, 'ate_std': 0.01, 're_mean': 0.002, 're_std': 0.0,
            'num_snippets': 9, 'ate_rmse_sim3': 1.5}

  results = {
      'depth': {'SCARED': {**depth, 'baselines': {
          'constant': {**depth, 'abs_rel': 0.2, 'pred_spread': 0.0, 'spread_ratio': 0.0},
          'mean_gt_inverse_depth': {**depth, 'abs_rel': 0.1, 'pred_spread': 0.0,
                                    'spread_ratio': 0.0}}}},
      'pose': {'SCARED': {seq: {**traj(0.07), 'baselines': {'identity': traj(0.3),
                                                            'constant_forward': traj(0.2)}}
                          for seq in ('1', '2')}},
      'total_m': 24.9, 'train_m': 2.93, 'speed_ms': 19.1,
  }
  zero_shot = {'depth': {'SCARED': {**depth, 'abs_rel': 0.09}}}
  rows = report.group_by_dataset(report.rows_from_results(zero_shot, 'Zero-shot DA V2')
                                 + report.rows_from_results(results, 'ours'))
  lines = report.table1_markdown(rows).splitlines()
  main = [l for l in lines if l.startswith('| SCARED |')]
  assert main[:6] == [
      '| SCARED | Zero-shot DA V2 | 0.090 | 0.350 | 4.500 | 0.980 | - | - | - | - | - |',
      '| SCARED | ours | 0.050 | 0.350 | 4.500 | 0.980 | 0.0700 | 0.0700 | 24.90 | 2.93 | 19.1 |',
      '| SCARED | baseline: constant depth | 0.200 | 0.350 | 4.500 | 0.980 | - | - | - | - | - |',
      '| SCARED | baseline: mean GT inverse depth (image-blind) | 0.100 | 0.350 | 4.500 | 0.980 '
      '| - | - | - | - | - |',
      '| SCARED | baseline: identity pose | - | - | - | - | 0.3000 | 0.3000 | - | - | - |',
      '| SCARED | baseline: constant forward motion | - | - | - | - | 0.2000 | 0.2000 | - | - '
      '| - |',
  ]
  assert '| Dataset | Method | Spread (pred) | Spread (GT) | Spread ratio |' in lines
  assert '| SCARED | ours | 0.100 | 0.200 | 0.500 |' in lines
  assert ('| SCARED | baseline: mean GT inverse depth (image-blind) | 0.000 | 0.200 | 0.000 |'
          in lines)
  assert '| SCARED 2 | baseline: identity pose | 0.3000 | 0.0100 | 0.0020 | 1.500 |' in lines
