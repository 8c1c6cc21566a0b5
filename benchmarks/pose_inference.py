"""Latency of one Reloc3r(X) pair: this JAX implementation vs the PyTorch reference, same machine.

The reference is mini-dust3r's CroCo blocks wired as Reloc3r with a torch pose head
(``tests/pose_torch_reference.py``); both run the same random weights in float32, batch 1, at
400×512 (800 tokens per view; Endo-FASt3r's input). JAX runs jitted and warmed, torch under
``inference_mode``, called in turn (JAX, torch, JAX, ...; ``benchmarks/timing.py``); the
script reports each side's median and the median over rounds of torch / JAX. The paper
quotes 26 ms per pair on its GPU; this script measures whatever backend JAX and torch find
(CPU here).

    python3 benchmarks/pose_inference.py                 # real size, 5 timed runs each
    python3 benchmarks/pose_inference.py --enc-depth 2 --dec-depth 2 --repeats 3   # quick
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import timing  # noqa: E402
from endofast3r_jax import xla_cpu  # noqa: E402

# What the entry points run with: convolutions through Eigen (endofast3r_jax/xla_cpu.py).
xla_cpu.apply_defaults()

import jax  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from flax import traverse_util  # noqa: E402

from endofast3r_jax.models.reloc3r import Reloc3r  # noqa: E402
from endofast3r_jax.weights.reloc3r import (  # noqa: E402
    convert_reloc3r_state_dict, reloc3r_variables_from_state_dict)
from tests.pose_torch_reference import TorchReloc3r, randomize_  # noqa: E402


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--height', type=int, default=400)
  parser.add_argument('--width', type=int, default=512)
  parser.add_argument('--head', default='reloc3rx', choices=('reloc3r', 'reloc3rx'))
  parser.add_argument('--enc-depth', type=int, default=24)
  parser.add_argument('--dec-depth', type=int, default=12)
  parser.add_argument('--warmup', type=int, default=1)
  parser.add_argument('--repeats', type=int, default=5)
  args = parser.parse_args()
  print('command: python3 benchmarks/pose_inference.py ' + shlex.join(sys.argv[1:]))

  torch_model = TorchReloc3r(args.head, enc_depth=args.enc_depth, dec_depth=args.dec_depth).eval()
  sd = randomize_(torch_model, seed=0)
  model = Reloc3r(head=args.head, enc_depth=args.enc_depth, dec_depth=args.dec_depth)
  variables = reloc3r_variables_from_state_dict(model, sd)
  if args.head == 'reloc3rx':  # the importer keeps reloc3rx's head fresh; give it torch's
    head = convert_reloc3r_state_dict({k: v for k, v in sd.items() if k.startswith('pose_head.')})
    variables['params']['head'] = traverse_util.unflatten_dict(
        {k[len('head/'):]: jax.numpy.asarray(v) for k, v in head.items()}, sep='/')
  del sd

  rng = np.random.default_rng(0)
  views = rng.uniform(-1, 1, (2, 1, args.height, args.width, 3)).astype(np.float32)
  jax_views = [jax.device_put(v) for v in views]
  torch_views = [torch.from_numpy(v).permute(0, 3, 1, 2).contiguous() for v in views]

  apply = jax.jit(model.apply)
  start = time.perf_counter()
  out = jax.block_until_ready(apply(variables, *jax_views))
  print(f'jax compile + first run: {time.perf_counter() - start:.1f} s')
  with torch.inference_mode():
    ref = torch_model(*torch_views)
  err = max(float(np.max(np.abs(np.asarray(o) - r.numpy())) / np.max(np.abs(r.numpy())))
            for o, r in zip(out['tokens'], ref[:2]))
  pose_err = float(np.max(np.abs(np.asarray(out['pose']) - ref[2].numpy())))
  print(f'parity: decoder tokens max|Δ|/max|ref| = {err:.2e}, pose max|Δ| = {pose_err:.2e}')

  def run_torch():
    with torch.inference_mode():
      torch_model(*torch_views)

  times = timing.alternating_ms(
      {'jax': lambda: jax.block_until_ready(apply(variables, *jax_views)), 'torch': run_torch},
      args.repeats, warmup=args.warmup)
  jax_all, torch_all = times['jax'], times['torch']
  jax_ms, torch_ms = timing.medians(times).values()
  device = jax.devices()[0]
  print(f'pair {args.height}x{args.width}, head {args.head}, {args.enc_depth}+{args.dec_depth} '
        f'blocks, batch 1, float32')
  print(f'jax   ({device.platform}: {device.device_kind}): median {jax_ms:8.1f} ms  '
        f'runs {[round(t, 1) for t in jax_all]}')
  print(f'torch (cpu, {torch.get_num_threads()} threads): median {torch_ms:8.1f} ms  '
        f'runs {[round(t, 1) for t in torch_all]}')
  print(f'ratio torch / jax = {timing.median_ratio(torch_all, jax_all):.2f}x   '
        '(median over rounds; paper: 26 ms per pair on its GPU)')


if __name__ == '__main__':
  main()
