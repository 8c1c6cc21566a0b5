"""Where one forward pass's time goes on this backend: XLA's executed ops, grouped by the module
that emitted them, from a profiler trace of the full-size networks (random weights, no torch).

    python3 benchmarks/op_profile.py pose            # a Reloc3rX pair at 400x512
    python3 benchmarks/op_profile.py depth --batch 4 # DA V2 Small at 256x320

Each executed op (a thunk of XLA:CPU, a kernel elsewhere) is named in the trace by its HLO
instruction; the compiled module's metadata gives the Flax module path and the primitive that
emitted it. Block indices are folded (``enc_blocks_7`` -> ``enc_blocks_*``) so that the table
sums over the blocks. Shares are of the traced ops' total, so a slow spell of a shared machine
scales every row alike; the ms are per forward pass.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import pathlib
import re
import shlex
import sys
import tempfile

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from endofast3r_jax import xla_cpu  # noqa: E402

xla_cpu.apply_defaults()

import jax  # noqa: E402
import numpy as np  # noqa: E402

# Trace events that are not ops: the executor's own spans, the host's Python frames, and the
# control-flow ops, whose spans hold their bodies' ops (counted on their own).
_NOT_OPS = re.compile(r'^(\$|ThunkExecutor|Threadpool|SlinkyThreadPool|PjitFunction|'
                      r'ParseArguments|CommonPjRt|end: |while|conditional|call\b)')
# Path components that are JAX's control flow or transforms, not Flax modules.
_NOT_MODULES = re.compile(r'^(cond|branch_\d+_fun|while|body|closed_call|checkpoint|remat|'
                          r'jvp\(.*\)|transpose\(.*\)|jit\(.*\)|.*\..*)$')


def _build(model: str, batch: int, height: int | None, width: int | None):
  """(apply, variables, inputs) of the full-size network."""
  rng = np.random.default_rng(0)
  if model == 'pose':
    from endofast3r_jax.models.reloc3r import Reloc3r  # pylint: disable=g-import-not-at-top
    net = Reloc3r(head='reloc3rx')
    inputs = [rng.uniform(-1, 1, (batch, height or 400, width or 512, 3)).astype(np.float32)
              for _ in range(2)]
  else:
    from endofast3r_jax.models.depth_anything import build_depth_anything  # pylint: disable=g-import-not-at-top
    net = build_depth_anything('vits', head='relative')
    inputs = [rng.uniform(0, 1, (batch, height or 256, width or 320, 3)).astype(np.float32)]
  inputs = [jax.device_put(x) for x in inputs]
  variables = jax.jit(net.init)(jax.random.PRNGKey(0), *inputs)
  return net.apply, variables, inputs


def op_sources(hlo_text: str) -> dict[str, str]:
  """HLO instruction name -> ``module/path :: primitive`` from its ``op_name`` metadata."""
  sources = {}
  for name, op_name in re.findall(r'%(\S+) = [^\n]*?metadata=\{op_name="([^"]+)"', hlo_text):
    parts = op_name.split('/')
    modules = [re.sub(r'_\d+$', '_*', p) for p in parts[:-1] if not _NOT_MODULES.match(p)]
    sources[name] = '/'.join(modules) + ' :: ' + parts[-1]
  return sources


def op_times(trace_dir: str) -> dict[str, float]:
  """Total microseconds per executed op name, from the profiler's Perfetto trace."""
  (path,) = pathlib.Path(trace_dir).rglob('perfetto_trace.json.gz')
  events = json.load(gzip.open(path))
  events = events['traceEvents'] if isinstance(events, dict) else events
  totals = collections.Counter()
  for event in events:
    if event.get('ph') == 'X' and not _NOT_OPS.match(event['name']):
      totals[event['name']] += event['dur']
  return totals


def profile(apply, variables, inputs, runs: int) -> collections.Counter:
  """Microseconds per forward pass of ``jit(apply)(variables, *inputs)``, by the source of
  each executed op (:func:`op_sources`), over ``runs`` traced passes after one warm-up."""
  compiled = jax.jit(apply).lower(variables, *inputs).compile()
  sources = op_sources(compiled.as_text())
  jax.block_until_ready(compiled(variables, *inputs))
  with tempfile.TemporaryDirectory() as trace_dir:
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
      for _ in range(runs):
        jax.block_until_ready(compiled(variables, *inputs))
    times = op_times(trace_dir)
  by_source = collections.Counter()
  for op, us in times.items():
    by_source[sources.get(op, f'(no metadata) {re.sub(r"[.]?[0-9]+$", "", op)}')] += us / runs
  return by_source


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('model', choices=('pose', 'depth'))
  parser.add_argument('--batch', type=int, default=1)
  parser.add_argument('--height', type=int, default=None, help='400 (pose) / 256 (depth)')
  parser.add_argument('--width', type=int, default=None, help='512 (pose) / 320 (depth)')
  parser.add_argument('--runs', type=int, default=2, help='traced forward passes')
  parser.add_argument('--top', type=int, default=25)
  args = parser.parse_args()
  print('command: python3 benchmarks/op_profile.py ' + shlex.join(sys.argv[1:]))

  by_source = profile(*_build(args.model, args.batch, args.height, args.width), args.runs)
  total = sum(by_source.values())
  print(f'{args.model}, batch {args.batch}: {total / 1e3:.1f} ms of ops per forward '
        f'({args.runs} traced)')
  print(f'{"ms":>9} {"share":>6}  module path :: primitive')
  for source, us in by_source.most_common(args.top):
    print(f'{us / 1e3:9.1f} {100 * us / total:5.1f}%  {source}')


if __name__ == '__main__':
  main()
