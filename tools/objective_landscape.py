r"""How precise must the pose be for the photometric objective to teach depth? A scan on a synthetic set.

    python tools/objective_landscape.py --data data/endoscope [--split train] [--every 25] \
        [--pose_errors 0,0 5,0 10,0 20,0 0,0.5 10,0.5] [--scales 0.7 0.85 1 1.2 1.4]

On the targets at every ``--every``-th frame of the split's sequences, with both neighbours as
sources, it evaluates the objective's photometric term (``geometry.warp_by_depth`` +
``losses.reprojection_loss``: 0.9 (1 - MS-SSIM) + 0.1 L1, no appearance flow, no mask) for

- depth maps of another shape: each image's GT depth d reshaped to s * m * (d / m)^p, with m
  its median; p is the log-log slope (1: the GT's shape, below 1: flattened) and s a scale;
- poses with an error: the GT translation turned by ``dir`` degrees about a random axis
  orthogonal to it and the GT rotation composed with a random ``rot``-degree rotation, one
  draw per pair (seed 0).

For each pose error it prints the lowest loss over the scales at each slope, and the scale
where slope 1 is lowest. With the GT pose
the minimum sits at the GT's shape; the gap between slope 1 and a flattened map is how much the
objective prefers the right shape, and so how much a depth network can learn from it at that
pose error. docs/training.md ("What the demo does not show yet") quotes its output.
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from endofast3r_jax import foundation  # pylint: disable=wrong-import-position
from endofast3r_jax import geometry  # pylint: disable=wrong-import-position
from endofast3r_jax import losses  # pylint: disable=wrong-import-position
from endofast3r_jax.data import synthetic  # pylint: disable=wrong-import-position

SLOPES = (0.4, 0.55, 0.7, 0.85, 1.0, 1.15)
SCALES = (0.7, 0.85, 1.0, 1.2, 1.4)


def pairs(sequences: list[foundation.Sequence_], every: int) -> dict[str, np.ndarray]:
  """Targets at every ``every``-th inner frame with each neighbour as a source: target, source
  images, the target's GT depth (holes filled with its median), K, and target-to-source poses."""
  out = {name: [] for name in ('target', 'source', 'depth', 'K', 'pose')}
  for seq in sequences:
    for n in range(every, len(seq.frames) - 1, every):
      depth = seq.depth[n]
      depth = np.where(depth > 0, depth, np.median(depth[depth > 0]))
      for m in (n - 1, n + 1):
        out['target'].append(seq.frames[n])
        out['source'].append(seq.frames[m])
        out['depth'].append(depth)
        out['K'].append(seq.intrinsics)
        out['pose'].append(np.linalg.inv(seq.cam_to_world[m]) @ seq.cam_to_world[n])
  return {k: np.stack(v).astype(np.float32) for k, v in out.items()}


def perturbed(poses: np.ndarray, direction_deg: float, rotation_deg: float,
              rng: np.random.Generator) -> np.ndarray:
  """``poses`` [P, 4, 4] with each translation turned by ``direction_deg`` and each rotation
  composed with a ``rotation_deg`` rotation, about random axes."""
  out = poses.copy()
  for pose in out:
    t = pose[:3, 3].astype(np.float64)
    axis = rng.normal(size=3)
    axis -= axis.dot(t) / t.dot(t) * t
    pose[:3, 3] = Rotation.from_rotvec(np.deg2rad(direction_deg) * axis
                                       / np.linalg.norm(axis)).apply(t)
    axis = rng.normal(size=3)
    turn = Rotation.from_rotvec(np.deg2rad(rotation_deg) * axis / np.linalg.norm(axis))
    pose[:3, :3] = turn.as_matrix() @ pose[:3, :3]
  return out


@jax.jit
def _photometric(source: jnp.ndarray, target: jnp.ndarray, depth: jnp.ndarray,
                 median: jnp.ndarray, k: jnp.ndarray, k_inv: jnp.ndarray, poses: jnp.ndarray,
                 slope: jnp.ndarray, scale: jnp.ndarray) -> jnp.ndarray:
  """The photometric term with each depth map reshaped to scale * median * (depth / median) **
  slope (``median`` [P, 1, 1], each map's own)."""
  reshaped = scale * median * (depth / median) ** slope
  warped = geometry.warp_by_depth(source, reshaped[..., None], k, k_inv, poses)
  return losses.reprojection_loss(warped, target, jnp.ones(target.shape[:3] + (1,)))


def landscape(data: dict[str, np.ndarray], poses: np.ndarray,
              scales: tuple[float, ...] = SCALES) -> np.ndarray:
  """[slopes, scales] photometric term of the reshaped GT depths under ``poses``."""
  source, target, depth, k = (jnp.asarray(data[name]) for name in ('source', 'target', 'depth',
                                                                   'K'))
  median = jnp.median(depth.reshape(len(depth), -1), axis=1)[:, None, None]
  fixed = (source, target, depth, median, k, jnp.linalg.inv(k), jnp.asarray(poses))
  return np.array([[float(_photometric(*fixed, p, s)) for s in scales] for p in SLOPES])


def main(argv: list[str] | None = None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  parser.add_argument('--data', required=True, help='a synthetic set (python -m '
                      'endofast3r_jax.data.synthetic)')
  parser.add_argument('--split', default='train', help='synthetic split role (train)')
  parser.add_argument('--every', type=int, default=25, help='target frame stride (25)')
  parser.add_argument('--pose_errors', nargs='*', default=['0,0', '5,0', '10,0', '20,0', '0,0.5',
                                                           '10,0.5'],
                      help='pose errors as dir,rot in degrees')
  parser.add_argument('--scales', type=float, nargs='*', default=list(SCALES),
                      help=f'depth scales to search at each slope {SCALES}')
  args = parser.parse_args(argv)
  meta = synthetic.read_metadata(args.data)
  sequences = foundation.load_sequences(args.data, args.split, int(meta['height']),
                                        int(meta['width']))
  data = pairs(sequences, args.every)
  scales = tuple(args.scales)
  print(f'{args.data} {args.split}: {len(data["target"])} pairs; lowest photometric term over '
        f'the scales {scales} at each log-log slope')
  print('pose error (dir, rot deg) | ' + ' | '.join(f'slope {p}' for p in SLOPES)
        + ' | slope 1 vs 0.7 | best scale at slope 1')
  for spec in args.pose_errors:
    direction_deg, rotation_deg = (float(x) for x in spec.split(','))
    poses = perturbed(data['pose'], direction_deg, rotation_deg, np.random.default_rng(0))
    table = landscape(data, poses, scales)
    best = table.min(axis=1)
    right, flat = best[SLOPES.index(1.0)], best[SLOPES.index(0.7)]
    print(f'{direction_deg:g}, {rotation_deg:g} | ' + ' | '.join(f'{v:.4f}' for v in best)
          + f' | {100 * (flat - right) / right:+.0f} % | '
          f'{scales[int(table[SLOPES.index(1.0)].argmin())]:g}')


if __name__ == '__main__':
  main()
