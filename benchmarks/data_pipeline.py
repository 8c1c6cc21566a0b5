"""Input-pipeline throughput: training batches per second at batch 4, 256×320, 3 frames.

  python3 benchmarks/data_pipeline.py [--root DIR] [--steps 40] [--workers 4]

Without ``--root`` it renders a small synthetic set (3 sequences × 30 frames) into a
temporary folder first (not timed). The figure covers decode, colour jitter, flips and
batching, with the configured prefetch, as the training loop consumes it.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))

from configs import default  # noqa: E402
from endofast3r_jax.data import pipeline, synthetic  # noqa: E402


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  parser.add_argument('--root', default='', help='an existing synthetic set (default: render one)')
  parser.add_argument('--steps', type=int, default=40)
  parser.add_argument('--workers', type=int, default=4)
  parser.add_argument('--batch_size', type=int, default=4)
  args = parser.parse_args()
  with tempfile.TemporaryDirectory() as tmp:
    root = args.root or os.path.join(tmp, 'synthetic')
    if not synthetic.is_generated(root):
      synthetic.generate(root, sequences=3, frames=30, seed=0)
    config = default.get_config()
    config.data.update(dataset='synthetic', root=root, num_workers=args.workers)
    config.optim.update(batch_size=args.batch_size, epochs=1000)
    with pipeline.train_batches(config, num_steps=args.steps + 5) as batches:
      for _ in range(5):  # warm-up: fill the prefetch queue and the thread pool
        next(batches)
      start = time.perf_counter()
      for _ in range(args.steps):
        next(batches)
      elapsed = time.perf_counter() - start
  print(f'command: python3 benchmarks/data_pipeline.py --steps {args.steps} '
        f'--workers {args.workers}')
  print(f'{args.steps / elapsed:.1f} batches/s at batch {args.batch_size}, 256x320, '
        f'3 frames, {args.workers} workers on {os.cpu_count()} CPU cores '
        f'({1000 * elapsed / args.steps:.0f} ms/batch)')


if __name__ == '__main__':
  main()
