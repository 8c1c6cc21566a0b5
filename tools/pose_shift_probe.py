r"""Can the demo's Reloc3r learn, from random weights, to compare two views at all?

    python tools/pose_shift_probe.py --data data/foundation_pose [--steps 2000] [--dense]

The easiest two-view task there is: ``foundation.crop_shift_batch``'s two horizontal crops of
one frame, view 2's ``s`` pixels right of view 1's (|s| <= 32), with the target pose a pure
translation in the direction (s / 16, 0, 1). Nothing in one view alone tells ``s``: a network
must compare them. This trains ``configs/demo.py``'s Reloc3r from random weights (the 9-D + SVD
head, ``foundation.pose_loss``, the foundation pretraining's optimiser) on the train split's
frames and reports the median direction error on val frames beside a constant (0, 0, 1)'s.
``--dense`` trains the token-flow probe of ``foundation.FlowPretext`` instead (each view-2
token's shift into view 1, by a linear probe: stage 1 of ``foundation.train_pose``) and
reports its median error beside that of predicting no shift. docs/training.md ("How the pose
foundation model came to read the motion") quotes its output.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # pylint: disable=wrong-import-position
import jax.numpy as jnp  # pylint: disable=wrong-import-position
import numpy as np  # pylint: disable=wrong-import-position

from endofast3r_jax import foundation  # pylint: disable=wrong-import-position


def shift_pose(flow: np.ndarray) -> np.ndarray:
  """The probe's pose target [B, 4, 4]: identity rotation, translation (s / 16, 0, 1)."""
  pose = np.tile(np.eye(4, dtype=np.float32), (len(flow), 1, 1))
  pose[:, 0, 3] = flow[:, 0, 0]
  pose[:, 2, 3] = 1.0
  return pose


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--data', required=True, help='a synthetic set (python -m '
                      'endofast3r_jax.data.synthetic --domain foundation)')
  parser.add_argument('--config', default='configs/demo.py', help='whose Reloc3r sizes to use')
  parser.add_argument('--steps', type=int, default=2000)
  parser.add_argument('--dense', action='store_true',
                      help='train the token-flow probe instead of the pose')
  parser.add_argument('--seed', type=int, default=0)
  args = parser.parse_args()
  config = foundation.load_config(args.config)
  height, width = int(config.data.height), int(config.data.width)
  crop = (height, width - foundation.CROP_SHIFT)
  if crop[0] % foundation.PATCH or crop[1] % foundation.PATCH:
    raise SystemExit(f'{args.config}: crops of {crop[0]}x{crop[1]} are not multiples of '
                     f'Reloc3r\'s {foundation.PATCH}-pixel patches')
  train = foundation.load_sequences(args.data, 'train', height, width)
  val = foundation.load_sequences(args.data, 'val', height, width)
  probe = foundation.FlowPretext(foundation.pose_network(config.model.pose))
  dummy = jnp.zeros((1, *crop, 3))
  params = probe.init(jax.random.key(args.seed), dummy, dummy)['params']

  def batch(data, size, rng):
    view1, view2, flow, valid = foundation.crop_shift_batch(data, size, rng)
    return view1, view2, flow, valid, shift_pose(flow)

  def loss_fn(params, view1, view2, flow, valid, pose):
    pred, pred_flow = probe.apply({'params': params}, view1, view2)
    if args.dense:
      return foundation.flow_loss(pred_flow, flow, valid)
    return foundation.pose_loss(pred, pose)

  params = foundation.fit(loss_fn, params,
                          lambda rng: batch(train, 8, rng), args.steps, 3e-4, args.seed, print,
                          'probe')
  view1, view2, flow, _, pose = batch(val, 64, np.random.default_rng(args.seed + 1))
  pred, pred_flow = jax.jit(lambda a, b: probe.apply({'params': params}, a, b))(view1, view2)
  if args.dense:
    probe_error = np.abs(np.asarray(pred_flow)[..., 0].mean(1) - flow[:, 0, 0])
    no_shift = np.median(np.abs(flow[:, 0, 0]))
    print(f'val ({len(pose)} crop pairs): flow probe median |error| '
          f'{np.median(probe_error):.3f} patches (no shift: {no_shift:.3f})')
    return
  error = foundation.translation_error_deg(np.asarray(pred), pose)
  constant = foundation.translation_error_deg(
      np.broadcast_to(foundation.CONSTANT_FORWARD, pose.shape), pose)
  print(f'val ({len(pose)} crop pairs): direction {np.median(error):.1f} deg '
        f'(constant (0, 0, 1): {np.median(constant):.1f})')


if __name__ == '__main__':
  main()
