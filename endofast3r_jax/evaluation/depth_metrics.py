"""Monocular depth metrics with per-image median scaling (docs/evaluation.md, Protocols).

This is the AF-SfMLearner / Monodepth2 ``evaluate_depth.py --eval_mono`` protocol that
SCARED and Hamlyn numbers in this line of work use:

1. the predicted *scaled* disparity (``disp_to_depth`` output) is resized to the
   ground-truth size with ``cv2.resize`` (bilinear) and inverted to depth;
2. valid pixels are ``min_depth < gt < max_depth``;
3. the prediction is multiplied by ``median(gt) / median(pred)`` over the valid pixels,
   then clipped to ``[min_depth, max_depth]``;
4. the seven errors are computed per image and averaged arithmetically over images.

Everything runs on the host in numpy, in the dtype of the inputs (float32 like the
reference), one image at a time so that a 551 x 1024 x 1280 ground truth never has to be
held next to a second array of the same size.
"""

from __future__ import annotations

import dataclasses
import warnings

import cv2
import numpy as np

from endofast3r_jax import geometry

METRIC_NAMES = ('abs_rel', 'sq_rel', 'rmse', 'rmse_log', 'a1', 'a2', 'a3')
MIN_DEPTH = 1e-3
MAX_DEPTH = 150.0


def disp_to_scaled_disp(disp: np.ndarray, min_depth: float = 0.1,
                        max_depth: float = 150.0) -> np.ndarray:
  """Sigmoid disparity in (0, 1) -> ``disp_to_depth``'s scaled disparity (1 / depth)."""
  disp = np.asarray(disp)
  return np.asarray(geometry.disp_to_depth(disp, min_depth, max_depth)[0], disp.dtype)


def compute_depth_errors(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
  """The seven errors of two 1-D arrays of valid depths, in ``METRIC_NAMES`` order."""
  if gt.shape != pred.shape or gt.ndim != 1:
    raise ValueError(f'gt and pred must be equal-length vectors, got {gt.shape} and {pred.shape}')
  thresh = np.maximum(gt / pred, pred / gt)
  diff = gt - pred
  return np.array([
      np.mean(np.abs(diff) / gt),
      np.mean(diff**2 / gt),
      np.sqrt(np.mean(diff**2)),
      np.sqrt(np.mean((np.log(gt) - np.log(pred))**2)),
      np.mean(thresh < 1.25),
      np.mean(thresh < 1.25**2),
      np.mean(thresh < 1.25**3),
  ], dtype=np.float64)


def resize_disparity(disp: np.ndarray, height: int, width: int) -> np.ndarray:
  """``cv2.resize`` bilinear of an [h, w] disparity to [height, width], as the reference."""
  disp = np.asarray(disp)
  if disp.ndim == 3 and disp.shape[-1] == 1:
    disp = disp[..., 0]
  if disp.ndim != 2:
    raise ValueError(f'expected an [h, w] disparity, got shape {disp.shape}')
  if disp.shape == (height, width):
    return disp
  return cv2.resize(disp, (width, height), interpolation=cv2.INTER_LINEAR)


def valid_mask(gt_depth: np.ndarray, min_depth: float = MIN_DEPTH,
               max_depth: float = MAX_DEPTH) -> np.ndarray:
  """The protocol's valid ground-truth pixels, ``min_depth < gt < max_depth``."""
  return np.logical_and(gt_depth > min_depth, gt_depth < max_depth)


@dataclasses.dataclass(frozen=True)
class FrameResult:
  """Errors of one image (``None`` when it has no valid ground truth) and its scale ratio."""
  errors: np.ndarray | None
  ratio: float


def evaluate_frame(scaled_disp: np.ndarray, gt_depth: np.ndarray, *,
                   min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH,
                   median_scaling: bool = True) -> FrameResult:
  """One image of the protocol: resize, invert, mask, median-scale, clip, errors.

  Args:
    scaled_disp: [h, w] (or [h, w, 1]) predicted scaled disparity (1 / depth, any scale).
    gt_depth: [H, W] ground-truth depth; invalid pixels are 0, NaN or out of range.
    min_depth, max_depth: the validity range and the clip range of the prediction.
    median_scaling: per-image median scaling (the mono protocol); off = absolute scale.
  """
  gt_depth = np.asarray(gt_depth)
  if gt_depth.ndim != 2:
    raise ValueError(f'expected an [H, W] ground-truth depth, got shape {gt_depth.shape}')
  disp = resize_disparity(scaled_disp, *gt_depth.shape)
  pred_depth = 1.0 / disp
  mask = valid_mask(gt_depth, min_depth, max_depth)
  if not mask.any():
    return FrameResult(None, float('nan'))
  pred = pred_depth[mask]
  gt = gt_depth[mask]
  ratio = np.median(gt) / np.median(pred) if median_scaling else np.ones((), pred.dtype)
  pred = np.clip(pred * ratio, min_depth, max_depth)
  return FrameResult(compute_depth_errors(gt, pred), float(ratio))


class DepthAccumulator:
  """Streams images through :func:`evaluate_frame` and averages the errors over images.

  Images without any valid ground-truth pixel are skipped (EndoDAC drops such frames on
  Hamlyn; the reference would return NaN for the whole split) and counted in ``skipped``.
  """

  def __init__(self, *, min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH,
               median_scaling: bool = True):
    self.min_depth = min_depth
    self.max_depth = max_depth
    self.median_scaling = median_scaling
    self.errors: list[np.ndarray] = []
    self.ratios: list[float] = []
    self.skipped = 0

  def add(self, scaled_disp: np.ndarray, gt_depth: np.ndarray) -> FrameResult:
    result = evaluate_frame(scaled_disp, gt_depth, min_depth=self.min_depth,
                            max_depth=self.max_depth, median_scaling=self.median_scaling)
    if result.errors is None:
      self.skipped += 1
    else:
      self.errors.append(result.errors)
      self.ratios.append(result.ratio)
    return result

  def add_batch(self, scaled_disps: np.ndarray, gt_depths) -> None:
    """``scaled_disps`` [B, h, w(, 1)] against a sequence of B [H, W] ground truths."""
    if len(scaled_disps) != len(gt_depths):
      raise ValueError(f'{len(scaled_disps)} predictions for {len(gt_depths)} ground truths')
    for disp, gt in zip(scaled_disps, gt_depths):
      self.add(disp, gt)

  def summary(self) -> dict[str, float]:
    """Mean errors over images, plus ``num_frames``, ``skipped`` and the ratio statistics."""
    if not self.errors:
      raise ValueError('no image with valid ground truth was evaluated')
    if self.skipped:
      warnings.warn(f'{self.skipped} image(s) without valid ground truth were skipped')
    mean = np.mean(np.stack(self.errors), axis=0)
    out = {name: float(v) for name, v in zip(METRIC_NAMES, mean)}
    ratios = np.asarray(self.ratios)
    med = float(np.median(ratios))
    out.update(num_frames=len(self.errors), skipped=self.skipped,
               ratio_median=med, ratio_std=float(np.std(ratios / med)))
    return out


def evaluate_depth(scaled_disps, gt_depths, *, min_depth: float = MIN_DEPTH,
                   max_depth: float = MAX_DEPTH, median_scaling: bool = True) -> dict[str, float]:
  """The whole protocol on aligned sequences of predictions and ground truths."""
  acc = DepthAccumulator(min_depth=min_depth, max_depth=max_depth, median_scaling=median_scaling)
  acc.add_batch(scaled_disps, gt_depths)
  return acc.summary()
