"""Attention on CPU: jax.nn.dot_product_attention, models/attention.py and torch's
scaled_dot_product_attention, forward and gradient, at the two ViTs' sizes.

    python3 benchmarks/attention.py [--repeats 9]

Sizes: Reloc3r's ViT-L at 400x512 (800 tokens, 16 heads of 64, the pair's two views), DA V2
Small at 256x320 (415 tokens, 6 heads of 64, batch 1 and 4) and the demo's largest (80
tokens, 3 heads of 32, batch 24). The three run in turn (``benchmarks/timing.py``); reports
medians in ms and the median over rounds of torch / ours.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import timing  # noqa: E402
from endofast3r_jax.models import attention  # noqa: E402

SIZES = {  # name: (batch, tokens, heads, head_dim)
    'Reloc3r ViT-L, 2 views': (2, 800, 16, 64),
    'DA V2 Small, batch 1': (1, 415, 6, 64),
    'DA V2 Small, batch 4': (4, 415, 6, 64),
    'demo Reloc3r, 24 views': (24, 80, 3, 32),
}


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--repeats', type=int, default=9)
  args = parser.parse_args()
  print('command: python3 ' + ' '.join(sys.argv))
  print(f'jax {jax.__version__}, torch {torch.__version__} ({torch.get_num_threads()} threads)')
  print(f'{"size":>24} | {"jax.nn fwd":>10} {"ours fwd":>9} {"torch fwd":>9} {"torch/ours":>10} | '
        f'{"jax.nn grad":>11} {"ours grad":>9} {"torch grad":>10} {"torch/ours":>10}')
  rng = np.random.default_rng(0)
  for name, (batch, tokens, heads, dim) in SIZES.items():
    q, k, v = (rng.standard_normal((batch, tokens, heads, dim)).astype(np.float32)
               for _ in range(3))
    w = rng.standard_normal(q.shape).astype(np.float32)
    forwards, grads = {}, {}
    for side, fn in (('jax.nn', jax.nn.dot_product_attention),
                     ('ours', attention.dot_product_attention)):
      forward = jax.jit(fn)
      grad = jax.jit(jax.grad(lambda q, k, v, fn=fn: jnp.sum(fn(q, k, v) * w), argnums=(0, 1, 2)))
      forwards[side] = lambda forward=forward: forward(q, k, v).block_until_ready()
      grads[side] = lambda grad=grad: jax.block_until_ready(grad(q, k, v))
    tq, tk, tv = (torch.from_numpy(t).transpose(1, 2).contiguous() for t in (q, k, v))
    tw = torch.from_numpy(w).transpose(1, 2)
    sdpa = torch.nn.functional.scaled_dot_product_attention
    leaves = [t.clone().requires_grad_() for t in (tq, tk, tv)]

    def torch_forward():
      with torch.inference_mode():
        sdpa(tq, tk, tv)

    forwards['torch'] = torch_forward
    grads['torch'] = lambda: torch.autograd.grad((sdpa(*leaves) * tw).sum(), leaves)
    cells = []
    for fns in (forwards, grads):
      times = timing.alternating_ms(fns, args.repeats)
      cells.append((*timing.medians(times).values(),
                    timing.median_ratio(times['torch'], times['ours'])))
    (nn_fwd, our_fwd, torch_fwd, fwd_ratio), (nn_grad, our_grad, torch_grad, grad_ratio) = cells
    print(f'{name:>24} | {nn_fwd:10.2f} {our_fwd:9.2f} {torch_fwd:9.2f} {fwd_ratio:10.2f} | '
          f'{nn_grad:11.2f} {our_grad:9.2f} {torch_grad:10.2f} {grad_ratio:10.2f}')


if __name__ == '__main__':
  main()
