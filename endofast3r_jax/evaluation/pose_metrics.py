"""Trajectory metrics on relative camera poses (docs/evaluation.md, Protocols).

The primary metric is SfMLearner's 5-frame snippet ATE used by AF-SfMLearner, DARES,
EndoDAC and Endo-FASt3r on SCARED (and, by inference, for StereoMIS in Table 3):

* poses ``T_n`` are relative, frame n+1 -> frame n;
* snippet i (i = 0 .. N-2) is ``T_i .. T_{i+L-2}`` (shorter near the end), chained from the
  identity by right-multiplication ``c <- c @ T`` into ``n_i`` positions (origin included);
* the first points are aligned by an offset, the scale is ``s = sum(gt . p) / sum(p^2)`` and
  ``ATE_i = sqrt(sum ||s p - gt||^2) / n_i`` (the root of the sum, divided by n; not an RMSE);
  a snippet whose prediction does not move (``sum p^2 = 0``, where the reference divides by
  zero) has s = 0, as every scale gives the same error;
* ``RE_i`` is the mean over the same ``n_i`` chained rotations of the angle of
  ``R_pred @ inv(R_gt)``, the identity first rotation included (radians).

Mean and (population) std over the N-1 snippets are reported. Everything is float64 numpy,
vectorised over snippets. A secondary whole-trajectory Sim(3)/SE(3) Umeyama ATE-RMSE (the
evo / StereoMIS-native protocol) is provided as :func:`aligned_ate_rmse`.
"""

from __future__ import annotations

import numpy as np


def _check_poses(poses: np.ndarray, name: str) -> np.ndarray:
  poses = np.asarray(poses, dtype=np.float64)
  if poses.ndim != 3 or poses.shape[1:] != (4, 4):
    raise ValueError(f'{name}: expected [N, 4, 4] relative poses, got shape {poses.shape}')
  return poses


def chain_poses(relative: np.ndarray) -> np.ndarray:
  """[N, 4, 4] relative poses -> [N+1, 4, 4] camera-to-world, ``c_0 = I``, ``c_k+1 = c_k T_k``."""
  relative = _check_poses(relative, 'relative')
  out = np.empty((relative.shape[0] + 1, 4, 4))
  out[0] = np.eye(4)
  for k, pose in enumerate(relative):
    out[k + 1] = out[k] @ pose
  return out


def snippets(relative: np.ndarray, snippet_length: int = 5) -> tuple[np.ndarray, np.ndarray]:
  """Chained snippets of every start i = 0 .. N-2.

  Returns:
    chained: [N-1, L, 4, 4], snippet i chained from the identity (padded with its last pose);
    valid: [N-1, L] bool, the first ``min(L-1, N-i) + 1`` points of each snippet.
  """
  relative = _check_poses(relative, 'relative')
  n = relative.shape[0]
  if n < 2:
    raise ValueError(f'need at least 2 relative poses for a snippet, got {n}')
  if snippet_length < 2:
    raise ValueError(f'snippet_length must be >= 2, got {snippet_length}')
  steps = snippet_length - 1
  starts = np.arange(n - 1)
  # Padding with identities keeps the chained pose constant past the end; those points are
  # masked out, matching the reference's shorter snippets.
  padded = np.concatenate([relative, np.broadcast_to(np.eye(4), (steps, 4, 4))])
  chained = np.empty((n - 1, snippet_length, 4, 4))
  chained[:, 0] = np.eye(4)
  for k in range(steps):
    chained[:, k + 1] = chained[:, k] @ padded[starts + k]
  lengths = np.minimum(steps, n - starts) + 1
  valid = np.arange(snippet_length)[None, :] < lengths[:, None]
  return chained, valid


def snippet_ate(gt_xyz: np.ndarray, pred_xyz: np.ndarray, valid: np.ndarray) -> np.ndarray:
  """Per-snippet ATE of [S, L, 3] positions, with [S, L] validity (docs/evaluation.md)."""
  w = valid[..., None].astype(np.float64)
  pred_xyz = pred_xyz + (gt_xyz[:, :1] - pred_xyz[:, :1])
  num = np.sum(gt_xyz * pred_xyz * w, axis=(1, 2))
  den = np.sum(pred_xyz**2 * w, axis=(1, 2))
  scale = np.divide(num, den, out=np.zeros_like(num), where=den > 0)
  err = (scale[:, None, None] * pred_xyz - gt_xyz) * w
  return np.sqrt(np.sum(err**2, axis=(1, 2))) / valid.sum(axis=1)


def rotation_angle(rot: np.ndarray) -> np.ndarray:
  """Angle (radians) of [..., 3, 3] rotations, by atan2 of the skew part and the trace."""
  s = np.linalg.norm(np.stack([rot[..., 0, 1] - rot[..., 1, 0],
                               rot[..., 1, 2] - rot[..., 2, 1],
                               rot[..., 0, 2] - rot[..., 2, 0]], axis=-1), axis=-1)
  c = np.trace(rot, axis1=-2, axis2=-1) - 1.0
  return np.arctan2(s, c)


def snippet_re(gt_rot: np.ndarray, pred_rot: np.ndarray, valid: np.ndarray) -> np.ndarray:
  """Per-snippet mean rotation error of [S, L, 3, 3] chained rotations."""
  angles = rotation_angle(pred_rot @ np.linalg.inv(gt_rot))
  return np.sum(angles * valid, axis=1) / valid.sum(axis=1)


def evaluate_relative_poses(pred: np.ndarray, gt: np.ndarray,
                            snippet_length: int = 5) -> dict[str, np.ndarray | float]:
  """Snippet ATE and RE of [N, 4, 4] predicted against [N, 4, 4] ground-truth relative poses.

  Returns a dict with ``ate_mean``, ``ate_std``, ``re_mean``, ``re_std`` (floats),
  ``num_snippets`` and the per-snippet arrays ``ate`` and ``re``.
  """
  pred = _check_poses(pred, 'pred')
  gt = _check_poses(gt, 'gt')
  if pred.shape != gt.shape:
    raise ValueError(f'pred has {pred.shape[0]} poses but gt has {gt.shape[0]}')
  pred_c, valid = snippets(pred, snippet_length)
  gt_c, _ = snippets(gt, snippet_length)
  ate = snippet_ate(gt_c[..., :3, 3], pred_c[..., :3, 3], valid)
  re = snippet_re(gt_c[..., :3, :3], pred_c[..., :3, :3], valid)
  return {
      'ate_mean': float(np.mean(ate)), 'ate_std': float(np.std(ate)),
      're_mean': float(np.mean(re)), 're_std': float(np.std(re)),
      'num_snippets': int(ate.shape[0]), 'ate': ate, 're': re,
  }


def umeyama(source: np.ndarray, target: np.ndarray,
            with_scale: bool = True) -> tuple[np.ndarray, np.ndarray, float]:
  """Least-squares (s, R, t) with ``target ~ s R source + t`` for [N, 3] point sets."""
  mu_s, mu_t = source.mean(0), target.mean(0)
  xs, xt = source - mu_s, target - mu_t
  cov = xt.T @ xs / source.shape[0]
  u, d, vt = np.linalg.svd(cov)
  sign = np.eye(3)
  if np.linalg.det(u) * np.linalg.det(vt) < 0:
    sign[2, 2] = -1.0
  rot = u @ sign @ vt
  var_s = np.mean(np.sum(xs**2, axis=1))
  if not with_scale:
    scale = 1.0
  else:  # a motionless source is best collapsed onto the target's centroid
    scale = float(np.trace(np.diag(d) @ sign) / var_s) if var_s > 0 else 0.0
  return rot, mu_t - scale * rot @ mu_s, scale


def aligned_ate_rmse(pred_c2w: np.ndarray, gt_c2w: np.ndarray, with_scale: bool = True) -> float:
  """Whole-trajectory ATE-RMSE after Umeyama Sim(3) (or SE(3)) alignment of positions."""
  p = _check_poses(pred_c2w, 'pred')[:, :3, 3]
  g = _check_poses(gt_c2w, 'gt')[:, :3, 3]
  rot, trans, scale = umeyama(p, g, with_scale)
  err = (scale * p @ rot.T + trans) - g
  return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
