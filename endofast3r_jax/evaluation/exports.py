"""Files that evaluation and prediction write: TUM trajectories, PLY point clouds, depth
colour maps and trajectory plots. Host-side numpy; no JAX.

Conventions:
* a trajectory is [N, 4, 4] camera-to-world poses, ``c_0 = I`` and ``c_{k+1} = c_k T_k`` for
  relative poses ``T_k`` (frame k+1 -> frame k), as the evaluation chains them;
* TUM lines are ``timestamp tx ty tz qx qy qz qw`` (scalar-last quaternion), readable by evo;
* colour maps show disparity (near = bright) through a perceptual matplotlib colormap.
"""

from __future__ import annotations

import os
from typing import Sequence

import cv2
import matplotlib
import numpy as np
from scipy.spatial.transform import Rotation

matplotlib.use('Agg')
from matplotlib import pyplot as plt  # pylint: disable=g-import-not-at-top,wrong-import-position


# ---------------------------------------------------------------------------- TUM trajectories
def write_tum(path: str, c2w: np.ndarray, timestamps: Sequence[float] | None = None) -> None:
  """Writes [N, 4, 4] camera-to-world poses as a TUM trajectory (evo's ``tum`` format)."""
  c2w = np.asarray(c2w, dtype=np.float64)
  if c2w.ndim != 3 or c2w.shape[1:] != (4, 4):
    raise ValueError(f'{path}: expected [N, 4, 4] poses, got shape {c2w.shape}')
  stamps = np.arange(len(c2w), dtype=np.float64) if timestamps is None else np.asarray(timestamps)
  if len(stamps) != len(c2w):
    raise ValueError(f'{path}: {len(stamps)} timestamps for {len(c2w)} poses')
  quats = Rotation.from_matrix(c2w[:, :3, :3]).as_quat()  # (x, y, z, w)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(path, 'w', encoding='utf-8') as f:
    f.write('# timestamp tx ty tz qx qy qz qw\n')
    for stamp, pose, q in zip(stamps, c2w, quats):
      values = (stamp, *pose[:3, 3], *q)
      f.write(' '.join(f'{v:.9g}' for v in values) + '\n')


# ---------------------------------------------------------------------------- point clouds
def backproject(depth: np.ndarray, K: np.ndarray, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
  """[H, W] depth -> ([M, 3] camera points, [M, 2] (row, col) indices) on a ``stride`` grid."""
  h, w = depth.shape
  rows, cols = np.mgrid[0:h:stride, 0:w:stride]
  rows, cols = rows.ravel(), cols.ravel()
  z = depth[rows, cols].astype(np.float64)
  pix = np.stack([cols, rows, np.ones_like(cols)], axis=0).astype(np.float64)
  rays = np.linalg.pinv(np.asarray(K, np.float64)[:3, :3]) @ pix
  return (rays * z[None]).T, np.stack([rows, cols], axis=1)


def fuse_point_cloud(depths: Sequence[np.ndarray], images: Sequence[np.ndarray], K: np.ndarray,
                     c2w: np.ndarray, *, stride: int = 4,
                     max_points: int | None = 2_000_000) -> tuple[np.ndarray, np.ndarray]:
  """World points [M, 3] and uint8 colours [M, 3] from per-frame depth, RGB in [0, 1], poses.

  Depths are at the images' resolution and ``K`` is the intrinsics at that resolution.
  """
  points, colours = [], []
  for depth, image, pose in zip(depths, images, c2w):
    pts, idx = backproject(depth, K, stride)
    ok = np.isfinite(pts).all(axis=1) & (pts[:, 2] > 0)
    pts, idx = pts[ok], idx[ok]
    points.append(pts @ pose[:3, :3].T + pose[:3, 3])
    colours.append(np.clip(image[idx[:, 0], idx[:, 1]] * 255.0 + 0.5, 0, 255).astype(np.uint8))
  points = np.concatenate(points) if points else np.zeros((0, 3))
  colours = np.concatenate(colours) if colours else np.zeros((0, 3), np.uint8)
  if max_points is not None and len(points) > max_points:
    keep = np.linspace(0, len(points) - 1, max_points).astype(np.int64)
    points, colours = points[keep], colours[keep]
  return points, colours


def write_ply(path: str, points: np.ndarray, colours: np.ndarray | None = None) -> None:
  """Binary little-endian PLY with float32 ``x y z`` and optional uint8 ``red green blue``."""
  points = np.asarray(points, np.float32)
  if points.ndim != 2 or points.shape[1] != 3:
    raise ValueError(f'{path}: expected [M, 3] points, got {points.shape}')
  fields = [('x', '<f4'), ('y', '<f4'), ('z', '<f4')]
  if colours is not None:
    colours = np.asarray(colours, np.uint8)
    if colours.shape != points.shape:
      raise ValueError(f'{path}: colours {colours.shape} do not match points {points.shape}')
    fields += [('red', 'u1'), ('green', 'u1'), ('blue', 'u1')]
  records = np.empty(len(points), dtype=fields)
  for i, axis in enumerate('xyz'):
    records[axis] = points[:, i]
  if colours is not None:
    for i, channel in enumerate(('red', 'green', 'blue')):
      records[channel] = colours[:, i]
  header = ['ply', 'format binary_little_endian 1.0', f'element vertex {len(points)}']
  header += [f'property {"float" if t == "<f4" else "uchar"} {name}' for name, t in fields]
  header += ['end_header']
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(path, 'wb') as f:
    f.write(('\n'.join(header) + '\n').encode('ascii'))
    f.write(records.tobytes())


# ---------------------------------------------------------------------------- depth colour maps
def colorize_disparity(disp: np.ndarray, cmap: str = 'magma',
                       vmax_percentile: float = 95.0) -> np.ndarray:
  """[H, W] disparity -> [H, W, 3] uint8 RGB; normalised to [min, 95th percentile]."""
  disp = np.asarray(disp, np.float64)
  if disp.ndim == 3 and disp.shape[-1] == 1:
    disp = disp[..., 0]
  if disp.ndim != 2:
    raise ValueError(f'expected an [H, W] disparity, got shape {disp.shape}')
  finite = disp[np.isfinite(disp)]
  lo = float(finite.min()) if finite.size else 0.0
  hi = float(np.percentile(finite, vmax_percentile)) if finite.size else 1.0
  norm = np.clip((np.nan_to_num(disp, nan=lo) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
  rgba = matplotlib.colormaps[cmap](norm)
  return (rgba[..., :3] * 255.0 + 0.5).astype(np.uint8)


def save_rgb_png(path: str, rgb: np.ndarray) -> None:
  """Writes an [H, W, 3] uint8 RGB image as PNG (cv2 stores BGR)."""
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  if not cv2.imwrite(path, cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)):
    raise OSError(f'could not write {path}')


def save_depth_png(path: str, disp: np.ndarray, cmap: str = 'magma') -> None:
  """Disparity colour map of one frame as PNG."""
  save_rgb_png(path, colorize_disparity(disp, cmap))


# ---------------------------------------------------------------------------- trajectory plots
def global_scale(pred_xyz: np.ndarray, gt_xyz: np.ndarray) -> float:
  """Least-squares scale s minimising ``||s pred - gt||`` (``visualize_pose.py``'s alignment)."""
  denom = float(np.sum(pred_xyz**2))
  return float(np.sum(pred_xyz * gt_xyz) / denom) if denom > 0 else 1.0


def plot_trajectory(path: str, pred_c2w: np.ndarray, gt_c2w: np.ndarray | None = None, *,
                    title: str = '', units: str = 'mm') -> float:
  """Top (x-z), side (y-z) and 3-D views of the predicted and ground-truth trajectories.

  With ground truth the prediction is scaled by one global least-squares factor, which is
  returned (1 without ground truth).
  """
  pred = np.asarray(pred_c2w)[:, :3, 3]
  scale = 1.0
  gt = None
  if gt_c2w is not None:
    gt = np.asarray(gt_c2w)[:, :3, 3]
    if len(gt) != len(pred):
      raise ValueError(f'{path}: {len(pred)} predicted poses but {len(gt)} ground-truth poses')
    scale = global_scale(pred, gt)
  pred = pred * scale
  fig = plt.figure(figsize=(13, 4.2))
  label = 'prediction' + (f' (x{scale:.3g})' if gt is not None else '')
  for i, (a, b) in enumerate(((0, 2), (1, 2))):
    ax = fig.add_subplot(1, 3, i + 1)
    if gt is not None:
      ax.plot(gt[:, a], gt[:, b], '-', color='0.2', lw=1.5, label='ground truth')
    ax.plot(pred[:, a], pred[:, b], '-', color='tab:orange', lw=1.2, label=label)
    ax.plot(pred[:1, a], pred[:1, b], 'o', color='tab:green', ms=5, label='start')
    ax.set_xlabel(f'{"xyz"[a]} [{units}]')
    ax.set_ylabel(f'{"xyz"[b]} [{units}]')
    ax.set_aspect('equal', adjustable='datalim')
    ax.grid(alpha=0.3)
    if i == 0:
      ax.legend(fontsize=8)
  ax = fig.add_subplot(1, 3, 3, projection='3d')
  if gt is not None:
    ax.plot(gt[:, 0], gt[:, 1], gt[:, 2], '-', color='0.2', lw=1.5)
  ax.plot(pred[:, 0], pred[:, 1], pred[:, 2], '-', color='tab:orange', lw=1.2)
  ax.set_xlabel('x')
  ax.set_ylabel('y')
  ax.set_zlabel('z')
  if title:
    fig.suptitle(title)
  fig.tight_layout()
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return scale
