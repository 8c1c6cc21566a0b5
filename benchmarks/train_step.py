r"""Train-step cost at the paper's full configuration, on whatever device is present.

    python benchmarks/train_step.py [--steps 3] [--batch 4] [--bf16] [--remat] [--fence]
                                    [--unrolled] [--compile-only | --lower-only]

Batch 4 of 256x320 frames (F = 3), Depth Anything V2 Small + DoMoRA, Reloc3r-512 (ViT-L
encoder, ViT-B decoder at 400x512) + DoMoRA with the Reloc3rX head, the AF-SfMLearner flow
nets, random weights. Reports the trace and compile times (the compile comes from JAX's
persistent cache when ``JAX_COMPILATION_CACHE_DIR`` names a folder that holds it), the median
step time, the peak device memory (where the backend reports it; the host's peak RSS on CPU),
XLA's buffer assignment (arguments, outputs, temporaries), the FLOPs of one step from XLA's
cost analysis (of the step with its block loops unrolled, compiled for that:
the analysis counts a loop's body once) and the achieved FLOP/s against a float32 matmul peak
measured in the same run,
the hours of the config's whole run at that step time (``optim.epochs`` epochs over the
shipped SCARED training split, the per-epoch validation not counted: the paper took 20 hours on
an A100), and the malloc in use (``LD_PRELOAD=libtcmalloc_minimal.so.4`` preloads a caching one:
docs/training.md, "The malloc on CPU"). Slow on CPU: use
``--steps 0`` (time the first step itself) or ``--compile-only`` (compile, FLOPs and buffer
sizes where the step would not fit in memory). ``--lower-only`` traces the step on abstract
inputs and prints XLA's cost analysis of the unoptimised program (no compile, no weights: about
a minute and a few GB, to compare the FLOPs of two versions of the step).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import resource
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from endofast3r_jax import xla_cpu  # pylint: disable=g-import-not-at-top,wrong-import-position

# XLA's CPU scheduler optimises for concurrency by default and runs rematerialised forward passes
# early, next to the originals, so every activation stays alive and --remat saves nothing (full
# step: 132.7 GiB of temporaries either way). The memory-minimising order makes --remat work on
# CPU. The flag touches only the CPU backend; it must be set before JAX starts.
CPU_SCHEDULER_FLAG = '--xla_cpu_enable_concurrency_optimized_scheduler=false'
xla_cpu.add_flag(CPU_SCHEDULER_FLAG)
# And what the entry points run with: convolutions through Eigen (endofast3r_jax/xla_cpu.py).
xla_cpu.apply_defaults()

import jax  # pylint: disable=g-import-not-at-top,wrong-import-position
import jax.numpy as jnp  # pylint: disable=wrong-import-position
import ml_collections  # pylint: disable=wrong-import-position
import numpy as np  # pylint: disable=wrong-import-position

from configs import scared  # pylint: disable=wrong-import-position
from endofast3r_jax import objective  # pylint: disable=wrong-import-position
from endofast3r_jax.data import pipeline  # pylint: disable=wrong-import-position
from endofast3r_jax.models import endofast3r  # pylint: disable=wrong-import-position
from endofast3r_jax.training import loop  # pylint: disable=wrong-import-position
from endofast3r_jax.training import optim  # pylint: disable=wrong-import-position
from endofast3r_jax.training import state as state_lib  # pylint: disable=wrong-import-position
from endofast3r_jax.training import step as step_lib  # pylint: disable=wrong-import-position


def matmul_peak(n: int, repeats: int = 5) -> float:
  """Achieved float32 FLOP/s of an n x n matmul on the default device (best of ``repeats``)."""
  a = jnp.ones((n, n), jnp.float32)
  f = jax.jit(lambda x: x @ x)
  f(a).block_until_ready()
  best = float('inf')
  for _ in range(repeats):
    t = time.perf_counter()
    f(a).block_until_ready()
    best = min(best, time.perf_counter() - t)
  return 2 * n**3 / best


def buffer_sizes_gib(compiled) -> dict[str, float] | None:
  """XLA's buffer assignment of the compiled step (GiB); temp is the live scratch peak."""
  memory = compiled.memory_analysis()
  if memory is None:
    return None
  return {name: round(getattr(memory, f'{name}_size_in_bytes') / 2**30, 2)
          for name in ('argument', 'output', 'temp', 'generated_code')}


def time_steps(compiled, state, batch, steps: int) -> tuple[float, dict]:
  """Median seconds per step over ``steps`` steps after a warm-up (the first step if 0)."""
  def timed_step(state):
    t = time.perf_counter()
    state, metrics, _ = compiled(state, batch)
    jax.block_until_ready(metrics)
    return state, metrics, time.perf_counter() - t

  state, metrics, first = timed_step(state)
  if steps == 0:
    return first, metrics
  times = []
  for _ in range(steps):
    state, metrics, seconds = timed_step(state)
    times.append(seconds)
  return statistics.median(times), metrics


def synthetic_batch(config, batch: int) -> dict[str, np.ndarray]:
  rng = np.random.default_rng(0)
  h, w, f = config.data.height, config.data.width, len(config.data.frame_ids)
  frames = rng.uniform(size=(batch, f, h, w, 3)).astype(np.float32)
  K = np.array([[0.82 * w, 0, 0.5 * w], [0, 1.02 * h, 0.5 * h], [0, 0, 1]], np.float32)
  K = np.tile(K, (batch, 1, 1))
  return {'frames': frames, 'frames_aug': frames, 'K': K, 'K_inv': np.linalg.inv(K)}


def paper_config(batch: int, *, bf16: bool = False, remat: bool = False,
                 fence: bool = False, loop_blocks: bool = True) -> ml_collections.ConfigDict:
  """configs/scared.py at global batch ``batch`` with the precision options of the flags."""
  config = scared.get_config()
  config.optim.batch_size = batch
  config.precision.backbone_dtype = 'bfloat16' if bf16 else 'float32'
  config.precision.remat = remat
  config.precision.gradient_fence = fence
  config.precision.loop_blocks = loop_blocks
  return config


def benchmark_task(config: ml_collections.ConfigDict) -> loop.Task:
  """The model and both phase losses of ``config``, random weights, no data."""
  model = endofast3r.build_model(config)
  options = objective.LossOptions(**config.loss)
  return loop.Task(
      init_variables=lambda rng: endofast3r.init_variables(model, rng, config),
      load_pretrained=lambda v: v,
      flow_loss=lambda *a: objective.flow_phase_loss(*a, model=model, options=options),
      main_loss=lambda *a: objective.main_phase_loss(*a, model=model, options=options),
      predict_depth=None, train_batches=None, eval_batches=None,
      steps_per_epoch=pipeline.steps_per_epoch(config),
      patterns=optim.phase_patterns(config))


def jit_train_step(config: ml_collections.ConfigDict, mesh: step_lib.DataParallel,
                   abstract_vars: dict, rng: jax.Array):
  """(the jit-compiled train step of ``config``, its ``create_state(variables)``)."""
  task = benchmark_task(config)
  phases = loop.build_phases(task, abstract_vars['params'], config.optim)
  create_state = lambda v: state_lib.create(v, {p.name: p.tx for p in phases}, rng)
  schedule = optim.schedule_from_config(config.optim, task.steps_per_epoch)
  return mesh.jit_step(step_lib.make_train_step(phases, schedule)), create_state


def xla_flops(compiled) -> float:
  cost = compiled.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  return float(cost.get('flops', float('nan')))


def flops_per_step(config: ml_collections.ConfigDict, compiled, mesh: step_lib.DataParallel,
                   abstract_vars: dict, rng: jax.Array, state, batch) -> float:
  """XLA's FLOPs of one step. Its cost analysis counts a loop's body once, so where the blocks
  run as loops (``precision.loop_blocks``) the count comes from the same step with the loops
  unrolled, compiled for that alone."""
  if not config.precision.loop_blocks:
    return xla_flops(compiled)
  unrolled = copy.deepcopy(config)
  unrolled.precision.loop_blocks = False
  step_fn, _ = jit_train_step(unrolled, mesh, abstract_vars, rng)
  return xla_flops(step_fn.lower(state, batch).compile())


def full_run_hours(step_s: float, config: ml_collections.ConfigDict) -> float:
  """Hours of ``config``'s whole run, ``optim.epochs`` epochs of its steps per epoch, at
  ``step_s`` seconds per step (the validation after each epoch not counted)."""
  return step_s * config.optim.epochs * pipeline.steps_per_epoch(config) / 3600


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  parser.add_argument('--steps', type=int, default=3,
                      help='timed steps after a warm-up one (3); 0 times the first step')
  parser.add_argument('--compile-only', action='store_true',
                      help='stop after the compile: FLOPs and XLA buffer sizes, no step')
  parser.add_argument('--lower-only', action='store_true',
                      help='trace on abstract inputs, FLOPs of the unoptimised program only '
                           '(its blocks unrolled: the cost analysis counts a loop body once)')
  parser.add_argument('--batch', type=int, default=4, help='global batch (4, the paper)')
  parser.add_argument('--matmul', type=int, default=4096, help='peak matmul size (4096)')
  parser.add_argument('--bf16', action='store_true', help='bfloat16 frozen-backbone compute')
  parser.add_argument('--remat', action='store_true', help='rematerialise frozen blocks')
  parser.add_argument('--fence', action='store_true',
                      help='precision.gradient_fence: finish each block\'s adapter gradients '
                           'before the block below starts its backward')
  parser.add_argument('--unrolled', action='store_true',
                      help='precision.loop_blocks=False: the transformer blocks unrolled, '
                           'one copy each in the program, instead of one loop per run of '
                           'equal blocks')
  args = parser.parse_args()
  print('command:', ' '.join([os.path.basename(sys.executable)] + sys.argv))
  print('XLA_FLAGS:', os.environ['XLA_FLAGS'])

  config = paper_config(args.batch, bf16=args.bf16, remat=args.remat, fence=args.fence,
                        loop_blocks=not (args.unrolled or args.lower_only))
  task = benchmark_task(config)

  mesh = step_lib.DataParallel.create()
  mesh.check_batch_size(args.batch)
  rng = jax.random.PRNGKey(0)
  abstract_vars = jax.eval_shape(task.init_variables, rng)
  step_fn, create_state = jit_train_step(config, mesh, abstract_vars, rng)
  if args.lower_only:
    batch = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype),
                         synthetic_batch(config, args.batch))
    lowered = step_fn.lower(jax.eval_shape(create_state, abstract_vars), batch)
    print('lowered:', json.dumps({
        'batch': args.batch, 'backbone_dtype': config.precision.backbone_dtype,
        'remat': config.precision.remat, 'gradient_fence': config.precision.gradient_fence,
        'unoptimised_flops_per_step': float(lowered.cost_analysis()['flops'])}))
    return
  variables = jax.jit(task.init_variables, out_shardings=mesh.replicated)(rng)
  state = jax.jit(create_state, out_shardings=mesh.replicated)(variables)
  del variables
  batch = mesh.shard_batch(synthetic_batch(config, args.batch))

  t = time.perf_counter()
  lowered = step_fn.lower(state, batch)
  lower_s = time.perf_counter() - t
  t = time.perf_counter()
  compiled = lowered.compile()  # from JAX's persistent cache when JAX_COMPILATION_CACHE_DIR has it
  compile_s = time.perf_counter() - t
  flops = flops_per_step(config, compiled, mesh, abstract_vars, rng, state, batch)

  result = {
      'device': f'{jax.device_count()} x {jax.devices()[0].device_kind}',
      'malloc': xla_cpu.malloc_library(), 'batch': args.batch,
      'backbone_dtype': config.precision.backbone_dtype,
      'remat': config.precision.remat, 'gradient_fence': config.precision.gradient_fence,
      'loop_blocks': config.precision.loop_blocks,
      'lower_s': round(lower_s, 1), 'compile_s': round(compile_s, 1),
      'xla_buffers_gib': buffer_sizes_gib(compiled), 'flops_per_step': flops,
  }
  print('compiled:', json.dumps(result), flush=True)
  if not args.compile_only:
    step_s, metrics = time_steps(compiled, state, batch, args.steps)
    peak = matmul_peak(args.matmul)
    mem = jax.devices()[0].memory_stats() or {}
    result.update({
        'step_s_median': round(step_s, 3), 'steps_timed': max(args.steps, 1),
        'peak_memory_gib': (round(mem['peak_bytes_in_use'] / 2**30, 2)
                            if 'peak_bytes_in_use' in mem else None),
        'host_peak_rss_gib': round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2),
        'achieved_flops_per_s': flops / step_s,
        'steps_per_epoch': task.steps_per_epoch, 'epochs': config.optim.epochs,
        'full_run_hours': round(full_run_hours(step_s, config), 2),
        'matmul_peak_flops_per_s': peak, 'fraction_of_matmul_peak': flops / step_s / peak,
        'main_loss': float(metrics['main/loss']), 'flow_loss': float(metrics['flow/loss']),
    })
  print('result:', json.dumps(result))


if __name__ == '__main__':
  main()
