"""The real Endo-FASt3r task at test widths, run through ``train_and_evaluate``.

``tiny_config(data_root)`` is configs/demo.py shrunk: 96x128 frames (MS-SSIM's 5 scales need
96), every network at a few blocks and channels, random init, the paper's trainable partition
of configs/default.py. Runnable as a script for the subprocess tests:
``python tests/real_task.py WORKDIR DATA_ROOT [key=value ...]``; a fresh run also writes the
variables it starts from to ``WORKDIR/initial_params.npz``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import sys

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from configs import default, demo  # pylint: disable=g-import-not-at-top,wrong-import-position
from endofast3r_jax.training import loop  # pylint: disable=g-import-not-at-top,wrong-import-position

HEIGHT, WIDTH = 96, 128


def tiny_config(data_root: str, **overrides):
  c = demo.get_config()
  c.data.root = data_root
  c.data.height, c.data.width = HEIGHT, WIDTH
  c.data.num_workers = 1
  c.model.allow_random_init = True
  c.model.depth.checkpoint = c.model.pose.checkpoint = ''
  depth = c.model.depth
  depth.width, depth.depth, depth.num_heads = 48, 4, 2
  depth.features, depth.out_channels, depth.out_indices = 16, (8, 16, 32, 32), (0, 1, 2, 3)
  depth.adapter.ranks = (6, 6, 4, 4)
  pose = c.model.pose
  pose.image_height, pose.image_width = HEIGHT, WIDTH
  pose.enc_width, pose.enc_depth, pose.enc_heads = 64, 2, 2
  pose.dec_width, pose.dec_depth, pose.dec_heads = 32, 2, 2
  pose.head_width = 32
  pose.adapter_encoder.ranks = (6, 4)
  pose.adapter_decoder.ranks = (4, 4)
  c.model.flow.resnet_width = 8
  c.model.flow.decoder_channels = (4, 8, 8, 16, 32)
  c.trainable = default.get_config().trainable  # the paper's partition
  c.optim.hold_steps = default.get_config().optim.hold_steps  # every network from step 1
  c.model.depth.calibrate_head = False  # random weights: nothing to re-read
  c.model.pose.calibrate_head = False
  c.optim.batch_size = 2
  c.optim.epochs = 1
  c.optim.steps_per_epoch = 1
  c.checkpoint.async_save = False
  c.logging.every_steps = 1
  c.logging.images_every_steps = 0
  c.logging.tensorboard = False
  c.logging.progress_bar = False
  c.eval.batch_size = 4
  c.eval.validate_at_start = False
  c.update_from_flattened_dict(overrides)  # dotted keys: 'optim.epochs'
  return c


def flat_numpy(tree) -> dict[str, np.ndarray]:
  return {jax.tree_util.keystr(k): np.asarray(v)
          for k, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def run(workdir: str, data_root: str, **overrides):
  config = tiny_config(data_root, **overrides)
  real = loop.endofast3r_task(config)

  def load_and_record(variables):
    variables = real.load_pretrained(variables)
    np.savez(os.path.join(workdir, 'initial_params.npz'), **flat_numpy(variables['params']))
    return variables

  # No validation: these runs check the step, and predict_depth would compile once more.
  task = dataclasses.replace(real, load_pretrained=load_and_record, eval_batches=None)
  return loop.train_and_evaluate(config, workdir, task=task)


if __name__ == '__main__':
  logging.basicConfig(level=logging.INFO, force=True)
  kwargs = dict((k, json.loads(v)) for k, v in (a.split('=', 1) for a in sys.argv[3:]))
  os.makedirs(sys.argv[1], exist_ok=True)
  summary = run(sys.argv[1], sys.argv[2], **kwargs)
  print('LOSSES', json.dumps(summary.last_train))
