r"""Does a Reloc3r checkpoint read the motion? Its errors against the frame gap, on a synthetic split.

    python tools/pose_by_gap.py --reloc3r_checkpoint endofast3r_jax/data/foundation/reloc3r_mini.safetensors \
        --data data/endoscope [--split val] [--config configs/demo.py] [--gaps 1 2 3 5 8]

For every pair of frames ``gap`` apart (view 1 the earlier one), through the zero-shot
predictor that ``eval.py`` uses: the median translation-direction error, beside a constant
forward motion's; the median rotation error, beside the GT rotation's size; and the median
cosine between the translations of pose(a, b) and pose(b, a)⁻¹ (1: the model reads the motion;
−1: it gives a pair the same motion in either order). A model that compares the views gets
better, relative to the motion, as the gap grows. docs/training.md ("What the demo does not show
yet") quotes its output.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from endofast3r_jax import foundation  # pylint: disable=wrong-import-position
from endofast3r_jax.evaluation import predictors  # pylint: disable=wrong-import-position


def gap_row(pose, sequences: list[foundation.Sequence_], gap: int) -> str:
  e = foundation.pose_errors(pose, sequences, gap)
  return (f'gap {gap}: direction {e["translation_deg_median"]:.1f} deg (constant forward '
          f'{e["constant_forward_translation_deg_median"]:.1f}), rotation '
          f'{e["rotation_deg_median"]:.2f} deg (GT rotation {e["gt_rotation_deg_median"]:.2f}), '
          f'swap cosine {e["swap_consistency_cosine_median"]:.2f}')


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--reloc3r_checkpoint', required=True, help='Reloc3r .pth or .safetensors')
  parser.add_argument('--data', required=True, help='a synthetic set (python -m '
                      'endofast3r_jax.data.synthetic)')
  parser.add_argument('--split', default='val', help='synthetic split role (val)')
  parser.add_argument('--config', default='configs/demo.py', help='sizes and zero-shot width')
  parser.add_argument('--gaps', type=int, nargs='+', default=[1, 2, 3, 5, 8])
  args = parser.parse_args()
  config = foundation.load_config(args.config)
  pose = predictors.zero_shot_reloc3r(args.reloc3r_checkpoint, config).pose
  sequences = foundation.load_sequences(args.data, args.split, int(config.data.height),
                                        int(config.data.width))
  print(f'{args.reloc3r_checkpoint} on {args.data} ({args.split}, {len(sequences)} sequences)')
  for gap in args.gaps:
    print(gap_row(pose, sequences, gap))


if __name__ == '__main__':
  main()
