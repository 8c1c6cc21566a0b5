"""Run a trained Endo-FASt3r on a folder of frames or a video.

    python -m endofast3r_jax.predict --checkpoint runs/demo --frames data/synthetic/dataset3/keyframe1/image_02/data \\
        --out runs/demo/predict [--config configs/demo.py] [--merge_adapters]
    python -m endofast3r_jax.predict --weights_folder best_weights_2025 --frames VIDEO.mp4 \\
        --out runs/released/predict          # the released model (configs/scared.py)

Writes to ``--out``:

* ``depth/{i:06d}.npy``: depth per frame (float32 [H, W], network units: ``disp_to_depth``
  of disp0, i.e. in [min_depth, max_depth] up to the monocular scale);
* ``depth/{i:06d}.png``: disparity colour map (magma);
* ``trajectory.tum``: camera-to-world poses chained from the pairs (I_n, I_n+1),
  ``c_0 = I``, ``c_{n+1} = c_n T_n`` (evo's TUM format; timestamps = frame indices);
* ``relative_poses.npz``: the [N-1, 4, 4] relative poses (key ``data``, frame n+1 -> n);
* ``points.ply``: the fused, subsampled, coloured point cloud in the first camera's frame;
* ``trajectory.png``: views of the trajectory.

It prints the latency per frame of the depth and pose networks (after one compiling call).
Without ``--config`` the config saved with the checkpoint is used, its
``compile_cache_dir`` included (with ``--weights_folder``: configs/scared.py). A missing checkpoint or frame source is one message and exit
status 1 (``--debug``: with the traceback); ``--verbose`` shows orbax's and JAX's logs.
"""

from __future__ import annotations

import functools
import os
import pathlib
import time
from typing import Iterator

from absl import app
from absl import flags
import cv2
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from ml_collections import config_flags

from endofast3r_jax import cli
from endofast3r_jax import compile_cache
from endofast3r_jax import preflight
from endofast3r_jax.data.errors import DataError
from endofast3r_jax.evaluation import depth_metrics
from endofast3r_jax.evaluation import exports
from endofast3r_jax.evaluation import pose_metrics

IMAGE_EXTS = ('.png', '.jpg', '.jpeg', '.bmp', '.tif', '.tiff')

_CONFIG = config_flags.DEFINE_config_file('config', None, 'Config file (default: the run\'s own).',
                                          lock_config=False)
_CHECKPOINT = flags.DEFINE_string('checkpoint', None, 'Run workdir or its checkpoints/ folder.')
_WEIGHTS = flags.DEFINE_string('weights_folder', None, 'The released Endo-FASt3r folder '
                               '(depth_model.pth, pose.pth, the four flow-net files).')
_STEP = flags.DEFINE_string('step', None, 'Checkpoint step: a number, "best", or latest if unset.')
_FRAMES = flags.DEFINE_string('frames', None, 'A folder of images (sorted by name) or a video.')
_OUT = flags.DEFINE_string('out', None, 'Output folder.')
_MERGE = flags.DEFINE_bool('merge_adapters', False, 'Fold the adapters into the kernels first.')
_MAX_FRAMES = flags.DEFINE_integer('max_frames', None, 'Use at most this many frames.')
_FRAME_STRIDE = flags.DEFINE_integer('frame_stride', 1, 'Use every n-th frame.')
_BATCH = flags.DEFINE_integer('batch_size', 1, 'Frames per network call (1: per-frame latency).')
_PLY_STRIDE = flags.DEFINE_integer('ply_stride', 4, 'Pixel stride of the point cloud.')
_PLY_EVERY = flags.DEFINE_integer('ply_every', 5, 'Fuse every n-th frame into the point cloud.')


# ------------------------------------------------------------------------------------ frames
def frame_paths(folder: str) -> list[pathlib.Path]:
  paths = sorted(p for p in pathlib.Path(folder).iterdir() if p.suffix.lower() in IMAGE_EXTS)
  if not paths:
    raise DataError(f'{folder}: no image files ({", ".join(IMAGE_EXTS)})')
  return paths


def read_frames(source: str, height: int, width: int, *, stride: int = 1,
                max_frames: int | None = None) -> Iterator[np.ndarray]:
  """float32 RGB [height, width, 3] in [0, 1] frames of an image folder or a video file."""
  from endofast3r_jax.data import images
  count = 0
  if os.path.isdir(source):
    for path in frame_paths(source)[::stride]:
      if max_frames is not None and count >= max_frames:
        return
      yield images.resize(images.read_rgb(path), height, width)
      count += 1
    return
  capture = cv2.VideoCapture(source)
  if not capture.isOpened():
    raise DataError(f'{source}: neither a folder nor a video that OpenCV can open')
  try:
    index = 0
    while max_frames is None or count < max_frames:
      ok, bgr = capture.read()
      if not ok:
        break
      if index % stride == 0:
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
        yield images.resize(rgb, height, width)
        count += 1
      index += 1
  finally:
    capture.release()
  if count == 0:
    raise DataError(f'{source}: the video has no frames')


# ------------------------------------------------------------------------------------ model
def _config(checkpoint: str) -> ml_collections.ConfigDict:
  if _CONFIG.value is not None:
    return _CONFIG.value
  from endofast3r_jax.training import checkpoint as ckpt
  return ml_collections.ConfigDict(ckpt.restore_config(checkpoint))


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
  from endofast3r_jax import objective
  from endofast3r_jax.data import scared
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


def main(argv: list[str]) -> None:
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments {argv[1:]}')
  for flag in (_FRAMES, _OUT):
    if not flag.value:
      raise app.UsageError(f'--{flag.name} is required')
  if bool(_CHECKPOINT.value) == bool(_WEIGHTS.value):
    raise app.UsageError('give --checkpoint (a run) or --weights_folder (the released model)')
  from endofast3r_jax.evaluation import predictors
  problems = (preflight.released_problems('--weights_folder', _WEIGHTS.value) if _WEIGHTS.value
              else preflight.run_problems('--checkpoint', _CHECKPOINT.value))
  if not os.path.exists(_FRAMES.value):
    problems.append(f'--frames: {_FRAMES.value} does not exist')
  preflight.require(problems)
  if _WEIGHTS.value:
    from endofast3r_jax import pretrained
    config = _CONFIG.value or pretrained.released_config()
  else:
    config = _config(_CHECKPOINT.value)
  # A run saved before config.compile_cache_dir existed gets the default.
  compile_cache.enable(config.get('compile_cache_dir', compile_cache.DEFAULT_DIR))
  if _WEIGHTS.value:
    model, variables, built = predictors.load_released(config, _WEIGHTS.value,
                                                       merge_adapters=_MERGE.value)
  else:
    step = _STEP.value
    step = int(step) if step is not None and step.isdigit() else step
    model, variables, built = predictors.load_trained(config, _CHECKPOINT.value, step,
                                                      merge_adapters=_MERGE.value)
  frames = list(read_frames(_FRAMES.value, config.data.height, config.data.width,
                            stride=_FRAME_STRIDE.value, max_frames=_MAX_FRAMES.value))
  predict(built, model, variables, frames, _OUT.value, batch_size=_BATCH.value,
          ply_stride=_PLY_STRIDE.value, ply_every=_PLY_EVERY.value)


if __name__ == '__main__':
  cli.run(main)
