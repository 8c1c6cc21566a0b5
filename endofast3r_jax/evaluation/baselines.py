"""Sanity baselines and the image-dependence figure (docs/evaluation.md, "Baselines").

Depth baselines are *predictions* (scaled disparities at the ground-truth size) that the
protocols score through exactly the method's code path (:func:`depth_metrics.evaluate_frame`,
median scaling included):

* ``constant``: the same value at every pixel of every image;
* ``mean_gt_inverse_depth``: the best image-independent map, the split's per-pixel mean of
  ``1 / gt`` over the frames where the pixel is valid (pixels never valid: the mean of
  ``1 / gt`` over every valid pixel). Ground truths of different sizes (Hamlyn's cropped and
  uncropped sequences) get one map per size.

Pose baselines are relative poses scored by the snippet ATE / RE code: ``identity`` (no
motion) and ``constant_forward`` (``[I | (0, 0, 1)]``, one unit forward along the optical
axis; the ATE's per-snippet scale makes the unit irrelevant).

The image-dependence figure of a set of maps is
``spread = mean_p std_i(x_ip) / mean_p mean_i(x_ip)``, where ``x_i`` is image i's inverse
depth at the ground-truth size divided by its own median, and p runs over the pixels valid in
every ground-truth frame (of that size; sizes are pooled pixel-wise). A method that ignores its
input has spread 0; one that predicts the GT has the GT's spread (``spread_ratio`` 1).
"""

from __future__ import annotations

import dataclasses
from typing import Iterable, Mapping

import numpy as np

from endofast3r_jax.evaluation import depth_metrics

Shape = tuple[int, ...]
DEPTH_BASELINES = ('constant', 'mean_gt_inverse_depth')
POSE_BASELINES = ('identity', 'constant_forward')


def inverse_ground_truth(gt: np.ndarray, valid: np.ndarray) -> np.ndarray:
  """``1 / gt`` on the valid pixels, 0 elsewhere, float64."""
  gt = np.asarray(gt, np.float64)
  return np.where(valid, 1.0 / np.where(valid, gt, 1.0), 0.0)


@dataclasses.dataclass(frozen=True)
class GroundTruthStats:
  """Per ground-truth size: the image-blind map and the pixels valid in every frame."""
  mean_inverse_depth: dict[Shape, np.ndarray]
  always_valid: dict[Shape, np.ndarray]


def _mean_map(total: np.ndarray, count: np.ndarray) -> np.ndarray:
  seen = count > 0
  fallback = total[seen].sum() / count[seen].sum() if seen.any() else 1.0
  out = np.full(total.shape, fallback)
  out[seen] = total[seen] / count[seen]
  return out.astype(np.float32)


def ground_truth_stats(gts: Iterable[np.ndarray], *, min_depth: float,
                       max_depth: float) -> GroundTruthStats:
  """One pass over the split's ground truths (validity as the depth protocol's)."""
  totals: dict[Shape, np.ndarray] = {}
  counts: dict[Shape, np.ndarray] = {}
  always: dict[Shape, np.ndarray] = {}
  for gt in gts:
    gt = np.asarray(gt)
    valid = depth_metrics.valid_mask(gt, min_depth, max_depth)
    if gt.shape not in totals:
      totals[gt.shape] = np.zeros(gt.shape)
      counts[gt.shape] = np.zeros(gt.shape, np.int64)
      always[gt.shape] = np.ones(gt.shape, bool)
    totals[gt.shape] += inverse_ground_truth(gt, valid)
    counts[gt.shape] += valid
    always[gt.shape] &= valid
  if not totals:
    raise ValueError('no ground-truth depth map to compute the baselines from')
  means = {shape: _mean_map(totals[shape], counts[shape]) for shape in totals}
  return GroundTruthStats(means, always)


def baseline_disparity(name: str, stats: GroundTruthStats, shape: Shape) -> np.ndarray:
  """The depth baseline ``name`` as a scaled disparity of the ground-truth size ``shape``."""
  if name == 'constant':
    return np.ones(shape, np.float32)
  if name == 'mean_gt_inverse_depth':
    return stats.mean_inverse_depth[shape]
  raise ValueError(f'unknown depth baseline {name!r}; expected one of {DEPTH_BASELINES}')


def baseline_poses(name: str, count: int) -> np.ndarray:
  """[count, 4, 4] relative poses of the pose baseline ``name``."""
  poses = np.tile(np.eye(4), (count, 1, 1))
  if name == 'constant_forward':
    poses[:, 2, 3] = 1.0
  elif name != 'identity':
    raise ValueError(f'unknown pose baseline {name!r}; expected one of {POSE_BASELINES}')
  return poses


class SpreadAccumulator:
  """Streams inverse-depth maps (at the GT size) into the across-image spread (module doc)."""

  def __init__(self, always_valid: Mapping[Shape, np.ndarray]):
    self._pixels = {shape: mask for shape, mask in always_valid.items() if mask.any()}
    # Sums of x - shift, shift = the first map, so that identical maps have exactly zero spread.
    self._shift: dict[Shape, np.ndarray] = {}
    self._sum: dict[Shape, np.ndarray] = {}
    self._sum_sq: dict[Shape, np.ndarray] = {}
    self._count: dict[Shape, int] = {}

  def add(self, inverse_depth: np.ndarray) -> None:
    shape = np.shape(inverse_depth)
    if shape not in self._pixels:
      return
    x = np.asarray(inverse_depth, np.float64)[self._pixels[shape]]
    x = x / np.median(x)
    if shape not in self._shift:
      self._shift[shape] = x
      self._sum[shape], self._sum_sq[shape] = np.zeros_like(x), np.zeros_like(x)
      self._count[shape] = 0
    d = x - self._shift[shape]
    self._sum[shape] += d
    self._sum_sq[shape] += d * d
    self._count[shape] += 1

  def value(self) -> float:
    """The spread; NaN when no pixel is valid in every frame."""
    if not self._count:
      return float('nan')
    means, stds = [], []
    for shape, n in self._count.items():
      d = self._sum[shape] / n
      means.append(self._shift[shape] + d)
      stds.append(np.sqrt(np.maximum(self._sum_sq[shape] / n - d * d, 0.0)))
    return float(np.mean(np.concatenate(stds)) / np.mean(np.concatenate(means)))


def spread_summary(pred: SpreadAccumulator, gt: SpreadAccumulator) -> dict[str, float]:
  """``pred_spread``, ``gt_spread`` and ``spread_ratio = pred_spread / gt_spread``."""
  pred_spread, gt_spread = pred.value(), gt.value()
  ratio = pred_spread / gt_spread if gt_spread > 0 else float('nan')
  return {'pred_spread': pred_spread, 'gt_spread': gt_spread, 'spread_ratio': ratio}
