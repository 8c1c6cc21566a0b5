"""Which XLA:CPU kernel library makes this project fastest against PyTorch, on this CPU.

jaxlib hands dots and convolutions to one of several libraries, chosen by XLA flags. For each
candidate below, this runs ``benchmarks/depth_inference.py`` and ``benchmarks/pose_inference.py``
(JAX and torch in the same process) and a warmed-up float32 matmul, in fresh processes with the
candidate's ``XLA_FLAGS``, and prints one table. Run it with nothing else on the cores
(docs/training.md, "CPU kernel libraries").

    python3 benchmarks/cpu_backends.py [--repeats 5] [--pose_repeats 2] [--only NAME ...]
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from endofast3r_jax import xla_cpu  # noqa: E402  pylint: disable=wrong-import-position

# name -> XLA_FLAGS. 'ynnpack' is jaxlib's default: YNNPACK fusions for dots and convolutions;
# 'ynnpack-dot+eigen-conv' is the entry points' (endofast3r_jax/xla_cpu.py), which the two
# inference scripts apply when XLA_FLAGS leaves the YNNPACK fusions unset.
CANDIDATES = {
    'ynnpack': '--xla_cpu_experimental_ynn_fusion_type=individual_dot,individual_convolution',
    'ynnpack-dot+eigen-conv': xla_cpu.CONVOLUTIONS_THROUGH_EIGEN,
    'eigen': '--xla_cpu_experimental_ynn_fusion_type=',
    'onednn-dot+ynnpack-conv': ('--xla_cpu_experimental_ynn_fusion_type=individual_convolution '
                                '--xla_cpu_use_onednn=true '
                                '--xla_cpu_experimental_onednn_fusion_type=dot'),
    'onednn-dot+eigen-conv': ('--xla_cpu_experimental_ynn_fusion_type= --xla_cpu_use_onednn=true '
                              '--xla_cpu_experimental_onednn_fusion_type=dot'),
}

MATMUL = r'''
import statistics, time, jax, jax.numpy as jnp, numpy as np, torch
n = 2048
a = np.random.default_rng(0).standard_normal((n, n), np.float32)
f = jax.jit(lambda x: x @ x)
x = jnp.asarray(a); f(x).block_until_ready()
t = torch.from_numpy(a); t @ t
def med(fn):
  out = []
  for _ in range(10):
    s = time.perf_counter(); fn(); out.append(time.perf_counter() - s)
  return statistics.median(out)
flop = 2 * n ** 3
print(f'matmul GFLOP/s jax {flop / med(lambda: f(x).block_until_ready()) / 1e9:.0f} '
      f'torch {flop / med(lambda: t @ t) / 1e9:.0f}')
'''


def _run(args: list[str], flags: str) -> str:
  env = dict(os.environ, XLA_FLAGS=flags)
  done = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, check=False)
  if done.returncode:
    raise RuntimeError(f'{" ".join(args)} with XLA_FLAGS={flags!r} failed:\n{done.stderr[-2000:]}')
  return done.stdout


def measure(flags: str, repeats: int, pose_repeats: int) -> dict[str, float]:
  """Matmul GFLOP/s, depth ms at batch 1 and 4, pose ms; torch's beside each."""
  out = {}
  m = re.search(r'jax (\d+) torch (\d+)', _run([sys.executable, '-c', MATMUL], flags))
  out['matmul_jax'], out['matmul_torch'] = float(m[1]), float(m[2])
  depth = _run([sys.executable, 'benchmarks/depth_inference.py', '--repeats', str(repeats)], flags)
  for batch in (1, 4):
    m = re.search(rf'{batch}x256x320\s+([\d.]+)\s+([\d.]+)', depth)
    out[f'depth{batch}_jax'], out[f'depth{batch}_torch'] = float(m[1]), float(m[2])
  pose = _run([sys.executable, 'benchmarks/pose_inference.py', '--repeats', str(pose_repeats)],
              flags)
  out['pose_jax'] = float(re.search(r'jax .*median\s+([\d.]+) ms', pose)[1])
  out['pose_torch'] = float(re.search(r'torch .*median\s+([\d.]+) ms', pose)[1])
  return out


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--repeats', type=int, default=5, help='depth_inference.py --repeats')
  parser.add_argument('--pose_repeats', type=int, default=2, help='pose_inference.py --repeats')
  parser.add_argument('--only', nargs='*', choices=sorted(CANDIDATES), default=None)
  args = parser.parse_args()
  print('command: python3 ' + ' '.join(sys.argv))
  print(f'{"library":>24} | {"matmul GFLOP/s jax/torch":>24} | {"depth 1x ms jax/torch":>22} | '
        f'{"depth 4x ms jax/torch":>22} | {"pose ms jax/torch":>20}')
  for name in args.only or CANDIDATES:
    try:
      r = measure(CANDIDATES[name], args.repeats, args.pose_repeats)
    except RuntimeError as error:  # a library that cannot compile these programs
      print(f'{name:>24} | failed: {str(error).strip().splitlines()[-1]}', flush=True)
      continue
    cell = lambda key, fmt: f'{r[key + "_jax"]:{fmt}} / {r[key + "_torch"]:{fmt}}'
    print(f'{name:>24} | {cell("matmul", ".0f"):>24} | {cell("depth1", ".1f"):>22} | '
          f'{cell("depth4", ".1f"):>22} | {cell("pose", ".0f"):>20}', flush=True)
  print('XLA_FLAGS per library:')
  for name in args.only or CANDIDATES:
    print(f'  {name}: {CANDIDATES[name]!r}')


if __name__ == '__main__':
  main()
