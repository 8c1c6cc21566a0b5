"""Whether two runs wrote the same model: the variables of one checkpoint step, array by array.

    python tools/compare_checkpoints.py RUN_A RUN_B --step 200

RUN_A and RUN_B are workdirs (or their ``checkpoints/`` folders). Prints how many arrays and
values the step holds and which arrays differ bitwise (their largest absolute difference);
exit status 1 if any does. The README's determinism check of the demo runs it on two
``train.py`` runs of ``configs/demo.py``.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402  pylint: disable=wrong-import-position
import numpy as np  # noqa: E402  pylint: disable=wrong-import-position

from endofast3r_jax import cli  # noqa: E402  pylint: disable=wrong-import-position
from endofast3r_jax.training import checkpoint  # noqa: E402  pylint: disable=wrong-import-position


def differences(a, b) -> tuple[int, int, dict[str, float]]:
  """(arrays, values, {path: max |a - b|} of the arrays that differ) of two variable trees with
  the same structure."""
  leaves_a = jax.tree_util.tree_leaves_with_path(a)
  leaves_b = jax.tree_util.tree_leaves_with_path(b)
  paths = [jax.tree_util.keystr(p) for p, _ in leaves_a]
  if paths != [jax.tree_util.keystr(p) for p, _ in leaves_b]:
    raise ValueError('the two checkpoints hold different variables')
  differing = {}
  for path, (_, x), (_, y) in zip(paths, leaves_a, leaves_b):
    x, y = np.asarray(x), np.asarray(y)
    if x.shape != y.shape or not np.array_equal(x, y):
      differing[path] = (float(np.max(np.abs(x.astype(np.float64) - y.astype(np.float64))))
                         if x.shape == y.shape else float('inf'))
  return len(paths), sum(np.asarray(x).size for _, x in leaves_a), differing


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('run_a')
  parser.add_argument('run_b')
  parser.add_argument('--step', default=None, help='a step number, "best", or the latest')
  args = parser.parse_args(argv)
  cli.configure_logging(verbose=False)  # orbax's read-only warnings
  step = int(args.step) if args.step and args.step.isdigit() else args.step
  arrays, values, differing = differences(checkpoint.restore_params(args.run_a, step),
                                          checkpoint.restore_params(args.run_b, step))
  print(f'step {args.step or "latest"}: {arrays} arrays, {values} values; '
        f'{len(differing)} differ')
  for path, diff in differing.items():
    print(f'  {path}: max |difference| {diff:.3g}')
  return 1 if differing else 0


if __name__ == '__main__':
  sys.exit(main())
