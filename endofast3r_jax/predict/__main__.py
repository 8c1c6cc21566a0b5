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

import os

from absl import app
from absl import flags
import ml_collections
from ml_collections import config_flags

from endofast3r_jax import cli
from endofast3r_jax import compile_cache
from endofast3r_jax import predict
from endofast3r_jax import preflight
from endofast3r_jax import pretrained
from endofast3r_jax.data import video
from endofast3r_jax.evaluation import predictors
from endofast3r_jax.training import checkpoint as ckpt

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


def _config(checkpoint: str) -> ml_collections.ConfigDict:
  if _CONFIG.value is not None:
    return _CONFIG.value
  return ml_collections.ConfigDict(ckpt.restore_config(checkpoint))


def main(argv: list[str]) -> None:
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments {argv[1:]}')
  for flag in (_FRAMES, _OUT):
    if not flag.value:
      raise app.UsageError(f'--{flag.name} is required')
  if bool(_CHECKPOINT.value) == bool(_WEIGHTS.value):
    raise app.UsageError('give --checkpoint (a run) or --weights_folder (the released model)')
  problems = (preflight.released_problems('--weights_folder', _WEIGHTS.value) if _WEIGHTS.value
              else preflight.run_problems('--checkpoint', _CHECKPOINT.value))
  if not os.path.exists(_FRAMES.value):
    problems.append(f'--frames: {_FRAMES.value} does not exist')
  preflight.require(problems)
  if _WEIGHTS.value:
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
  frames = list(video.read_frames(_FRAMES.value, config.data.height, config.data.width,
                                  stride=_FRAME_STRIDE.value, max_frames=_MAX_FRAMES.value))
  predict.predict(built, model, variables, frames, _OUT.value, batch_size=_BATCH.value,
                  ply_stride=_PLY_STRIDE.value, ply_every=_PLY_EVERY.value)


if __name__ == '__main__':
  cli.run(main)
