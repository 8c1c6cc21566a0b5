"""Float32 matmuls at the ViT-L's shapes: XLA:CPU's dot library against torch's, in turn.

    python3 benchmarks/matmul.py [--repeats 20]

The Reloc3rX pair's dense layers (1600 tokens: qkv 1024->3072, fc1 1024->4096, fc2
4096->1024) are about two thirds of its time (``benchmarks/op_profile.py pose``), so the rate
of these products bounds how close the pair can come to torch. Reports GFLOP/s per side and
the median over rounds of torch's time / XLA's.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import timing  # noqa: E402
from endofast3r_jax import xla_cpu  # noqa: E402

xla_cpu.apply_defaults()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

SHAPES = {  # name: (m, k, n)
    'square 2048': (2048, 2048, 2048),
    'ViT-L qkv': (1600, 1024, 3072),
    'ViT-L fc1': (1600, 1024, 4096),
    'ViT-L fc2': (1600, 4096, 1024),
}


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--repeats', type=int, default=20)
  args = parser.parse_args()
  print('command: python3 ' + ' '.join(sys.argv))
  print(f'jax {jax.__version__}, torch {torch.__version__} ({torch.get_num_threads()} threads)')
  print(f'{"shape":>12} {"m x k x n":>17} {"XLA GFLOP/s":>12} {"torch GFLOP/s":>14} '
        f'{"torch/XLA":>10}')
  rng = np.random.default_rng(0)
  dot = jax.jit(jnp.dot)
  for name, (m, k, n) in SHAPES.items():
    a, b = rng.standard_normal((m, k), np.float32), rng.standard_normal((k, n), np.float32)
    ja, jb, ta, tb = jax.device_put(a), jax.device_put(b), torch.from_numpy(a), torch.from_numpy(b)
    times = timing.alternating_ms({'xla': lambda: dot(ja, jb).block_until_ready(),
                                   'torch': lambda: torch.mm(ta, tb)}, args.repeats, warmup=3)
    median = timing.medians(times)
    gflop = 2 * m * k * n / 1e9
    print(f'{name:>12} {f"{m}x{k}x{n}":>17} {gflop / median["xla"] * 1e3:12.0f} '
          f'{gflop / median["torch"] * 1e3:14.0f} '
          f'{timing.median_ratio(times["torch"], times["xla"]):10.2f}')


if __name__ == '__main__':
  main()
