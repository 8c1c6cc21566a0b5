r"""Where a trajectory's snippet ATE comes from: direction, length, rotation, or a mean offset.

    python tools/pose_offset.py --gt data/endoscope/splits/gt_poses_sq2.npz \
        runs/demo/eval_exports/trajectories/synthetic_sq2_pred_poses.npz \
        runs/demo/eval_exports/zero_shot_reloc3r/trajectories/synthetic_sq2_pred_poses.npz

For each file of relative poses that ``eval.py`` exported (npz, key ``data``, [N, 4, 4]), scored
against the GT relative poses by ``eval.py``'s snippet ATE:

- ``ate``: as predicted;
- ``gt length`` / ``gt rotation``: with each pair's translation length, or its rotation, taken
  from the GT (what the ATE would be if that part were right);
- ``offset``: the mean of the predicted unit translations minus the GT's, in camera
  coordinates (x right, y down, z forward);
- ``ate without offset``: with that mean offset taken out of every unit translation, the
  length kept;
- ``direction``: the median angle between predicted and GT translations.

docs/training.md ("The adapted pose's vertical offset") quotes its output.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from endofast3r_jax import foundation  # pylint: disable=wrong-import-position
from endofast3r_jax.evaluation import pose_metrics  # pylint: disable=wrong-import-position
from endofast3r_jax.evaluation import protocols  # pylint: disable=wrong-import-position


def _unit(v: np.ndarray) -> np.ndarray:
  return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _with_translations(poses: np.ndarray, translations: np.ndarray) -> np.ndarray:
  out = poses.copy()
  out[:, :3, 3] = translations
  return out


def offset_report(pred: np.ndarray, gt: np.ndarray) -> dict[str, float | np.ndarray]:
  """The figures above for [N, 4, 4] predicted and GT relative poses."""
  ate = lambda poses: pose_metrics.evaluate_relative_poses(poses, gt)['ate_mean']
  length = np.linalg.norm(pred[:, :3, 3], axis=-1, keepdims=True)
  direction, gt_direction = _unit(pred[:, :3, 3]), _unit(gt[:, :3, 3])
  offset = direction.mean(0) - gt_direction.mean(0)
  gt_rotation = pred.copy()
  gt_rotation[:, :3, :3] = gt[:, :3, :3]
  return {
      'ate': ate(pred),
      'ate_gt_length': ate(_with_translations(
          pred, direction * np.linalg.norm(gt[:, :3, 3], axis=-1, keepdims=True))),
      'ate_gt_rotation': ate(gt_rotation),
      'offset': offset,
      'ate_without_offset': ate(_with_translations(pred, _unit(direction - offset) * length)),
      'direction_deg_median': float(np.median(foundation.translation_error_deg(pred, gt))),
  }


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--gt', required=True, help='GT relative poses (npz, [N, 4, 4])')
  parser.add_argument('pred', nargs='+', help="eval.py's *_pred_poses.npz files")
  args = parser.parse_args()
  gt = protocols.load_relative_poses(args.gt).astype(np.float64)
  for path in args.pred:
    pred = protocols.load_relative_poses(path).astype(np.float64)
    if pred.shape != gt.shape:
      raise SystemExit(f'{path}: {pred.shape[0]} poses, but {args.gt} has {gt.shape[0]}')
    r = offset_report(pred, gt)
    print(f'{path}\n  ate {r["ate"]:.4f}  gt length {r["ate_gt_length"]:.4f}  gt rotation '
          f'{r["ate_gt_rotation"]:.4f}  ate without offset {r["ate_without_offset"]:.4f}  '
          f'offset (x, y, z) {np.array2string(r["offset"], precision=3)}  direction '
          f'{r["direction_deg_median"]:.1f} deg')


if __name__ == '__main__':
  main()
