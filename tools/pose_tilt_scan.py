r"""Which translation direction does the training objective prefer? A scan about the GT pose.

    python tools/pose_tilt_scan.py --config configs/demo.py --checkpoint runs/demo --step 250 \
        --config.data.root=data/endoscope [--batches 12] [--max_tilt 6] [--length 1.0]

On the first ``--batches`` training batches (no flips, so that a tilt means the same direction
in every sample), it evaluates the main phase's objective (``objective.main_phase_loss``: the
checkpoint's depth and appearance-flow nets, its optical flow for the mask, the reprojection
against the brightness-calibrated target, and the regularisers) with the GT poses of the
training frames in place of the pose network's (``loss.pose_source='ground_truth'``), their
translation turned by a tilt of -max..max degrees, one at a time:

- about the camera's x axis, which moves the direction up (negative tilt: down, +y) or down;
- about its y axis, which moves it left or right.

The GT translation is in mm; it is scaled into the checkpoint's depth units by the run's own
validation ``ratio_median`` at that step (``metrics.csv``), times ``--length``. It prints, per
axis, the tilt of the lowest loss and the loss at each tilt relative to that lowest.
docs/training.md ("The adapted pose's vertical offset") quotes its output.
"""

from __future__ import annotations

import csv
import functools
import os
import sys

from absl import app
from absl import flags
import jax
import numpy as np
from ml_collections import config_flags
from scipy.spatial.transform import Rotation

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from endofast3r_jax import objective  # pylint: disable=wrong-import-position
from endofast3r_jax.data import pipeline  # pylint: disable=wrong-import-position
from endofast3r_jax.models import endofast3r  # pylint: disable=wrong-import-position
from endofast3r_jax.training import checkpoint as ckpt  # pylint: disable=wrong-import-position

config_flags.DEFINE_config_file('config', None, 'Config file (configs/*.py).', lock_config=False)
flags.DEFINE_string('checkpoint', None, 'Run workdir.', required=True)
flags.DEFINE_integer('step', None, 'Checkpoint step.', required=True)
flags.DEFINE_integer('batches', 12, 'Training batches to average over.')
flags.DEFINE_integer('max_tilt', 6, 'Largest tilt, degrees (1-degree steps).')
flags.DEFINE_float('length', 1.0, 'Multiplies the scaled GT translation.')
FLAGS = flags.FLAGS

AXES = {'x (up / down)': 0, 'y (left / right)': 1}


def validation_ratio(workdir: str, step: int) -> float:
  with open(os.path.join(workdir, 'metrics.csv'), newline='') as f:
    for row in csv.DictReader(f):
      if row['split'] == 'val' and int(row['step']) == step:
        return float(row['ratio_median'])
  raise SystemExit(f'{workdir}/metrics.csv has no validation row at step {step}')


def main(_) -> None:
  config = FLAGS.config
  config.data.augment.flip_prob = 0.0
  config.data.augment.vflip_prob = 0.0
  config.loss.pose_source = 'ground_truth'
  config.loss.ground_truth_translation_scale = (
      FLAGS.length / validation_ratio(FLAGS.checkpoint, FLAGS.step))
  model = endofast3r.build_model(config)
  variables = ckpt.restore_params(FLAGS.checkpoint, FLAGS.step)
  loss_fn = jax.jit(functools.partial(
      objective.main_phase_loss, model=model, options=objective.LossOptions(**config.loss),
      frame_ids=tuple(config.data.frame_ids)))
  batches = list(pipeline.train_batches(config, start_step=0, process_index=0, process_count=1,
                                        num_steps=FLAGS.batches))
  tilts = np.arange(-FLAGS.max_tilt, FLAGS.max_tilt + 1)
  for name, axis in AXES.items():
    rotations = Rotation.from_rotvec(np.radians(tilts)[:, None] * np.eye(3)[axis]).as_matrix()
    totals = np.zeros(len(tilts))
    for batch in batches:
      for i, tilt in enumerate(rotations):
        poses = np.array(batch['pose_gt'])
        poses[..., :3, 3] = poses[..., :3, 3] @ tilt.T
        loss, _ = loss_fn(variables['params'], variables['batch_stats'],
                          {**batch, 'pose_gt': poses}, jax.random.PRNGKey(0))
        totals[i] += float(loss)
    relative = ' '.join(f'{t:+d}:{v:.4f}' for t, v in zip(tilts, totals / totals.min()))
    print(f'about {name}: lowest at {tilts[totals.argmin()]:+d} deg; {relative}', flush=True)


if __name__ == '__main__':
  app.run(main)
