"""Depth, trajectory, point cloud and plot of a run on a sequence of frames: the library side
of ``python -m endofast3r_jax.predict`` (the command and its flags are in ``__main__.py``)."""

from __future__ import annotations

import functools
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from endofast3r_jax import objective
from endofast3r_jax.data import scared
from endofast3r_jax.data.errors import DataError
from endofast3r_jax.evaluation import depth_metrics
from endofast3r_jax.evaluation import exports
from endofast3r_jax.evaluation import pose_metrics


class Timer:
  """Accumulated wall time of blocking calls, per module, excluding each first call."""

  def __init__(self):
    self.seconds: dict[str, float] = {}
    self.frames: dict[str, int] = {}
    self._warm: set[tuple[str, tuple[int, ...]]] = set()

  def __call__(self, name: str, fn, *args, frames: int):
    key = (name, tuple(np.shape(args[-1])))
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    if key in self._warm:
      self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start
      self.frames[name] = self.frames.get(name, 0) + frames
    self._warm.add(key)
    return out

  def report(self) -> str:
    parts = [f'{name} {1e3 * self.seconds[name] / self.frames[name]:.1f} ms/frame'
             for name in self.seconds if self.frames[name]]
    return 'latency per frame: ' + (', '.join(parts) if parts else
                                    'n/a (too few frames after the compiling call)')


def predict(config, model, variables, frames: list[np.ndarray], out_dir: str, *,
            batch_size: int = 1, ply_stride: int = 4, ply_every: int = 5) -> dict[str, str]:
  """Depth, trajectory, point cloud and plot of ``frames``; returns the paths written."""
  if len(frames) < 2:
    raise DataError(f'need at least 2 frames for a trajectory, got {len(frames)}')
  depth_fn = jax.jit(functools.partial(objective.predict_depth, model=model))
  pose_fn = jax.jit(functools.partial(objective.predict_pose, model=model))
  timer = Timer()
  min_depth, max_depth = config.model.depth.min_depth, config.model.depth.max_depth
  depth_dir = os.path.join(out_dir, 'depth')
  os.makedirs(depth_dir, exist_ok=True)
  depths = []
  for start in range(0, len(frames), batch_size):
    batch = jnp.asarray(np.stack(frames[start:start + batch_size]))
    disp = np.asarray(timer('depth', depth_fn, variables, batch, frames=len(batch)))
    disp = disp[..., 0] if disp.ndim == 4 else disp
    scaled = depth_metrics.disp_to_scaled_disp(disp, min_depth, max_depth)
    for i, d in enumerate(scaled, start):
      depth = (1.0 / d).astype(np.float32)
      np.save(os.path.join(depth_dir, f'{i:06d}.npy'), depth)
      exports.save_depth_png(os.path.join(depth_dir, f'{i:06d}.png'), d)
      depths.append(depth)
  relative = []
  for start in range(0, len(frames) - 1, batch_size):
    stop = min(start + batch_size, len(frames) - 1)
    a = jnp.asarray(np.stack(frames[start:stop]))
    b = jnp.asarray(np.stack(frames[start + 1:stop + 1]))
    relative.append(np.asarray(timer('pose', pose_fn, variables, a, b, frames=len(a)),
                               np.float64))
  relative = np.concatenate(relative)
  c2w = pose_metrics.chain_poses(relative)
  paths = {
      'trajectory': os.path.join(out_dir, 'trajectory.tum'),
      'relative_poses': os.path.join(out_dir, 'relative_poses.npz'),
      'ply': os.path.join(out_dir, 'points.ply'),
      'plot': os.path.join(out_dir, 'trajectory.png'),
      'depth': depth_dir,
  }
  exports.write_tum(paths['trajectory'], c2w)
  np.savez_compressed(paths['relative_poses'], data=relative.astype(np.float32))
  k, _ = scared.intrinsics(config.data.height, config.data.width)
  keep = list(range(0, len(frames), max(1, ply_every)))
  points, colours = exports.fuse_point_cloud([depths[i] for i in keep], [frames[i] for i in keep],
                                             k, c2w[keep], stride=ply_stride)
  exports.write_ply(paths['ply'], points, colours)
  exports.plot_trajectory(paths['plot'], c2w, title=f'{len(frames)} frames', units='model units')
  print(timer.report())
  print(f'wrote {len(frames)} depth maps to {depth_dir}, {len(points)} points to {paths["ply"]}, '
        f'{paths["trajectory"]} and {paths["plot"]}')
  return paths
