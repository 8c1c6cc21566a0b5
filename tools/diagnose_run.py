r"""Where a synthetic-data run's depth and pose stand against the ground truth, per checkpoint.

    python tools/diagnose_run.py --config configs/demo.py --checkpoint runs/demo \
        [--steps 100 300] [--split val] [--every 10] [--reloc3r_checkpoint FILE]

For each checkpoint step, on every ``--every``-th frame of the split's sequences:

- depth, per output scale s (each scale's disparity upsampled to full size, median-scaled per
  image like the evaluation): AbsRel and the median depth in the network's units;
- the depth map's shape: the slope of log(pred) against log(GT) over all valid pixels (1 is
  right; below 1 is flattened), the mean log error of the farthest fifth of the pixels, and
  scale 0's AbsRel in each fifth of every image's GT depth, nearest first;
- pose, on the consecutive pairs starting at those frames (view 1 = the earlier frame, the
  temporal order): the median cosine between predicted and GT translations, the median
  rotation error and the GT rotation (degrees);
- scale agreement: the predicted translation's ratio to the GT's against the depth's, whose
  quotient is 1 when depth and pose describe the same scene size;
- each whole sequence of the split as a trajectory, numbered in the split's order and scored
  by ``eval.py``'s code (5-frame snippet ATE, beside the constant forward motion's): with
  ``--split train``, whether the pose learns on the sequences it trains on.
  ``--reloc3r_checkpoint`` adds the zero-shot Reloc3r's. Below each, what the ATE is made of:
  the median angle between predicted and GT translations over all its pairs, and the ATE again
  with each predicted translation given the GT's length, then the GT's direction.

``--data_root`` scores another set than the config's, such as one rendered with longer held-out
sequences (docs/training.md, "The embedded demo").

docs/training.md ("What the demo does not show yet") quotes its output.
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from endofast3r_jax import foundation  # pylint: disable=wrong-import-position
from endofast3r_jax import geometry  # pylint: disable=wrong-import-position
from endofast3r_jax.data import synthetic  # pylint: disable=wrong-import-position
from endofast3r_jax.evaluation import depth_metrics  # pylint: disable=wrong-import-position
from endofast3r_jax.evaluation import predictors  # pylint: disable=wrong-import-position
from endofast3r_jax.evaluation import protocols  # pylint: disable=wrong-import-position
from endofast3r_jax.models.endofast3r import EndoFASt3r  # pylint: disable=wrong-import-position
from endofast3r_jax.training import checkpoint as ckpt  # pylint: disable=wrong-import-position


def scale_disparities(model, variables, config, images: np.ndarray) -> list[np.ndarray]:
  """Every output scale's scaled disparity (1 / depth), upsampled to the frames' size."""
  disps = model.apply(variables, jnp.asarray(images), train=False,
                      method=EndoFASt3r.disparities)
  size = (len(images),) + images.shape[1:3] + (1,)
  return [depth_metrics.disp_to_scaled_disp(np.asarray(jax.image.resize(d, size, 'bilinear')),
                                            config.model.depth.min_depth,
                                            config.model.depth.max_depth)[..., 0]
          for d in disps]


def abs_rel_by_depth_fifth(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
  """AbsRel [5] of a median-scaled prediction in each fifth of one image's valid GT depths
  (gt > 0), nearest first."""
  valid = gt > 0
  pred, gt = pred[valid] * np.median(gt[valid]) / np.median(pred[valid]), gt[valid]
  fifth = np.minimum((np.argsort(np.argsort(gt)) * 5) // len(gt), 4)
  return np.array([np.mean(np.abs(pred[fifth == k] - gt[fifth == k]) / gt[fifth == k])
                   for k in range(5)])


def depth_rows(scaled: list[np.ndarray], gts: np.ndarray, config) -> tuple[list[str], float]:
  """Per-scale AbsRel (the evaluation's own per-image protocol) and median depth, scale 0's
  shape (log-log slope, far-fifth bias, AbsRel per fifth of the GT depth); and scale 0's
  median depth / GT ratio."""
  rows, ratios = [], None
  for s, disp in enumerate(scaled):
    frames = [depth_metrics.evaluate_frame(d, g, min_depth=config.eval.min_depth,
                                           max_depth=config.eval.max_depth)
              for d, g in zip(disp, gts)]
    rows.append(f'  depth scale {s}: AbsRel {np.mean([f.errors[0] for f in frames]):.3f}, '
                f'median depth {np.median(1.0 / disp):.3f}')
    ratios = [f.ratio for f in frames] if s == 0 else ratios
  log_error, log_gt = [], []
  for d, g, ratio in zip(1.0 / scaled[0], gts, ratios):
    valid = g > 0
    log_error.append(np.log(d[valid] * ratio / g[valid]))
    log_gt.append(np.log(g[valid] / np.median(g[valid])))
  log_error, log_gt = np.concatenate(log_error), np.concatenate(log_gt)
  slope = np.polyfit(log_gt, log_gt + log_error, 1)[0]
  far = log_gt >= np.quantile(log_gt, 0.8)
  rows.append(f'  depth shape: log-log slope {slope:.3f}, mean log error of the farthest '
              f'fifth {log_error[far].mean():+.3f}')
  fifths = np.mean([abs_rel_by_depth_fifth(1.0 / d, g) for d, g in zip(scaled[0], gts)], axis=0)
  rows.append('  depth AbsRel by fifth of GT depth, near to far: '
              + ' '.join(f'{v:.3f}' for v in fifths))
  return rows, float(np.median(1.0 / np.asarray(ratios)))


def sequence_poses(predictor, sequences, batch_size: int) -> list[np.ndarray]:
  """Each sequence's predicted poses [N − 1, 4, 4] of its consecutive pairs (frame n+1 ->
  frame n, view 1 the earlier frame), as eval.py predicts a trajectory."""
  return [protocols.predict_relative_poses(predictor, zip(seq.frames[:-1], seq.frames[1:]),
                                           batch_size=batch_size) for seq in sequences]


def translation_cosines(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
  """Cosine [N] between each predicted and GT translation of relative poses [N, 4, 4]."""
  t, g = pred[:, :3, 3], gt[:, :3, 3]
  return (t * g).sum(-1) / (np.linalg.norm(t, axis=-1) * np.linalg.norm(g, axis=-1))


def pose_rows(poses, sequences, every: int, depth_ratio: float) -> list[str]:
  """Translation cosine, rotation error and scale agreement on every ``every``-th pair of
  :func:`sequence_poses`."""
  cosines, rotation_errors, gt_rotations, ratios = [], [], [], []
  for seq_poses, seq in zip(poses, sequences):
    pred = seq_poses[::every]
    gt = synthetic.relative_poses(seq.cam_to_world)[::every].astype(np.float64)
    t, g = pred[:, :3, 3], gt[:, :3, 3]
    cosines.append(translation_cosines(pred, gt))
    rotation_errors.append(foundation.rotation_error_deg(pred, gt))
    gt_rotations.append(foundation.rotation_error_deg(np.broadcast_to(np.eye(4), gt.shape), gt))
    ratios.append(np.linalg.norm(t, axis=-1) / np.linalg.norm(g, axis=-1))
  cosines, ratios = np.concatenate(cosines), np.median(np.concatenate(ratios))
  return [f'  pose: translation cosine median {np.median(cosines):.3f} (min {cosines.min():.3f}),'
          f' rotation error {np.median(np.concatenate(rotation_errors)):.3f} deg (GT rotation '
          f'{np.median(np.concatenate(gt_rotations)):.3f} deg)',
          f'  scale: depth / GT {depth_ratio:.4f}, translation / GT {ratios:.4f}, '
          f'quotient {depth_ratio / ratios:.2f} (1 = depth and pose agree)']


def translation_parts(pred: np.ndarray, gt: np.ndarray,
                      snippet_length: int) -> tuple[float, float, float]:
  """What a trajectory's snippet ATE is made of, for relative poses [N, 4, 4]: the median angle
  (degrees) between predicted and GT translations, and the ATE with each predicted translation
  given the GT's length (its direction and the rotations kept), then the GT's direction (its
  length and the rotations kept)."""
  pred, gt = pred.astype(np.float64), gt.astype(np.float64)
  t, g = pred[:, :3, 3], gt[:, :3, 3]
  t_norm = np.linalg.norm(t, axis=-1, keepdims=True)
  g_norm = np.linalg.norm(g, axis=-1, keepdims=True)
  angles = np.degrees(np.arccos(np.clip(translation_cosines(pred, gt), -1.0, 1.0)))
  gt_lengths, gt_directions = pred.copy(), pred.copy()
  gt_lengths[:, :3, 3] = t / t_norm * g_norm
  gt_directions[:, :3, 3] = g / g_norm * t_norm
  ate = lambda p: protocols.score_trajectory(p, gt, snippet_length=snippet_length,
                                             with_baselines=False)['ate_mean']
  return float(np.median(angles)), ate(gt_lengths), ate(gt_directions)


def trajectory_rows(poses, sequences, snippet_length: int) -> list[str]:
  """eval.py's snippet ATE of each sequence's :func:`sequence_poses`, with the constant
  forward motion's beside it, and its :func:`translation_parts`."""
  rows = []
  for k, (seq_poses, seq) in enumerate(zip(poses, sequences), start=1):
    gt = synthetic.relative_poses(seq.cam_to_world)
    summary = protocols.score_trajectory(seq_poses, gt, snippet_length=snippet_length)
    angle, with_lengths, with_directions = translation_parts(seq_poses, gt, snippet_length)
    rows.append(f'  trajectory {k}: ATE {summary["ate_mean"]:.4f} (constant forward '
                f'{summary["baselines"]["constant_forward"]["ate_mean"]:.4f})')
    rows.append(f'    translation direction error median {angle:.1f} deg; ATE with the GT\'s '
                f'lengths {with_lengths:.4f}, with the GT\'s directions {with_directions:.4f}')
  return rows


def main(argv: list[str] | None = None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  parser.add_argument('--config', required=True, help='the run\'s config file')
  parser.add_argument('--checkpoint', required=True, help='run workdir or its checkpoints/')
  parser.add_argument('--steps', type=int, nargs='*', default=None,
                      help='checkpoint steps (default: every saved step)')
  parser.add_argument('--split', default='val', help='synthetic split role (val)')
  parser.add_argument('--every', type=int, default=10, help='frame stride (10)')
  parser.add_argument('--reloc3r_checkpoint', default='',
                      help='also score this zero-shot Reloc3r on the trajectories')
  parser.add_argument('--data_root', default='',
                      help='the synthetic set to score (default: the config\'s data.root)')
  args = parser.parse_args(argv)
  config = foundation.load_config(args.config)
  config.data.root = args.data_root or config.data.root
  sequences = foundation.load_sequences(config.data.root, args.split, config.data.height,
                                        config.data.width)
  images = np.concatenate([s.frames[::args.every] for s in sequences])
  gts = np.concatenate([s.depth[::args.every] for s in sequences])
  directory = ckpt.checkpoint_dir(args.checkpoint)
  steps = args.steps or sorted(int(n) for n in os.listdir(directory) if n.isdigit())
  print(f'{args.checkpoint}: {len(images)} {args.split} frames')
  if args.reloc3r_checkpoint:
    print(f'zero-shot {args.reloc3r_checkpoint}')
    zero_shot = predictors.zero_shot_reloc3r(args.reloc3r_checkpoint, config)
    for row in trajectory_rows(sequence_poses(zero_shot, sequences, config.eval.batch_size),
                               sequences, config.eval.snippet_length):
      print(row)
  for step in steps:
    model, variables, built = predictors.load_trained(config, args.checkpoint, step)
    predictor = predictors.trained(built, model, variables)
    rows, depth_ratio = depth_rows(scale_disparities(model, variables, built, images), gts, built)
    poses = sequence_poses(predictor, sequences, built.eval.batch_size)
    print(f'step {step}')
    for row in (rows + pose_rows(poses, sequences, args.every, depth_ratio)
                + trajectory_rows(poses, sequences, built.eval.snippet_length)):
      print(row)


if __name__ == '__main__':
  main()
